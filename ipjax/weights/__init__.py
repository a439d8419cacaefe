"""Weights on disk, for every part of the system: the declarative torch <-> ipjax name tables
(`mapping`, one `ModelTable` per model: `vggt`, `iperceive`; Qwen3-VL's beside its model in
`ipjax.vlm.hf_checkpoint`), strict import and export of the released checkpoints' formats (VGGT's
state_dict, safetensors),
and the exported-model directory (`iperceive.save_checkpoint`: Orbax parameters + `model_config.json`)
that the trainer writes and inference reads.

The command-line converters in `convert/` are thin front ends over this package (convert/ imports
ipjax, never the reverse), beside the PyTorch reference models they are checked against.
"""
