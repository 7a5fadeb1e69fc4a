"""Table III: gru_shape — shape stream only (masked image + tip angle).

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/gru_shape.py --workdir runs/gru_shape
"""

from cforce import configs


def get_config():
  return configs.base('gru_shape')
