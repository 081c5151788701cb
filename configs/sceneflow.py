"""The paper's Scene Flow recipe: 10 epochs on the 35,454 train pairs, Adam 1e-3, crop 256x576,
batch 3, D = 192, loss 0.4 * d1 + 1.2 * d2; evaluated on FlyingThings3D TEST. These are
configs/default.py's values; this file names the data.

  python train.py --config=configs/sceneflow.py --workdir=runs/sceneflow \
      --config.data.root=/data/SceneFlow
"""

from configs import default


def get_config():
  """Returns the Scene Flow ConfigDict."""
  config = default.get_config()
  config.data.name = "sceneflow"
  return config
