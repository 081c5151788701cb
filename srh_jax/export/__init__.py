"""Serialised inference functions: jax.export StableHLO (stablehlo.py) and ONNX (onnx.py).

  python -m srh_jax.export OUT --height H --width W --max_disp D [--format onnx]
"""
