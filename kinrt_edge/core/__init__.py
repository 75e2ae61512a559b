"""The numpy-only core every other layer stands on; it imports nothing else of the project.

errors.py           the exception tree
joints.py           the DIYRobot's joint and camera order
config.py           the KinRT model config and presets
tokenizer.py        the prompt tokenizer of the demo models (words, bytes, state bins)
paligemma_tokenizer.py  openpi's prompts with the PaliGemma SentencePiece model a bundle carries
transforms.py       normalization, images, delta actions: observation -> graph inputs -> joint targets
manifest.py         the typed bundle manifest, its reader and writer, the graph IO names
manifest_schema.py  the manifest's JSON Schema
fsio.py             the one atomic file write
"""
