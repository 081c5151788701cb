"""Procedural synthetic stereo pairs with exact ground truth (generator.py), built from scene
layouts (layouts.py), shapes (shapes.py), textures (textures.py) and camera effects
(photometry.py).

  sample = synthetic.generate(seed=0, index=7, height=256, width=512, max_disp=96)
  dataset = synthetic.SyntheticDataset(seed=0, length=10_000, height=256, width=512, max_disp=96)
"""

from srh_jax.data.synthetic.generator import STYLES
from srh_jax.data.synthetic.generator import SyntheticDataset
from srh_jax.data.synthetic.generator import generate
from srh_jax.data.synthetic.generator import render
from srh_jax.data.synthetic.generator import right_view_coordinates
