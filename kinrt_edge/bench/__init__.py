"""`kinrt-edge bench`: torch eager vs ONNX Runtime fp32 vs int8 on the same weights, inputs and threads.

backend_sources.py checkpoint / bundles per backend (exports and quantizes what is missing)
observations.py  seeded camera-like observations, the same for every backend
runner.py        the interleaved run and the report dict
torch_variants.py torch under each thread policy (passive, default, single), one worker process each
probe.py         subprocess figures: cold start, peak RSS, sgemm peak
flops.py         FLOPs per graph (analytic, checked against the ONNX graphs)
fidelity.py      action error and router agreement against a reference backend
stats.py         percentiles and ratios
schema.py        the JSON schema of --json
report.py        rich tables
"""
