"""Training side of kinrt-edge: the KinRT policy in torch, checkpoints and ONNX export. The only package that imports torch."""
