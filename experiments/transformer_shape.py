"""Table III: transformer_shape — shape stream only (masked image + tip angle).

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/transformer_shape.py --workdir runs/transformer_shape
"""

from cforce import configs


def get_config():
  return configs.base('transformer_shape')
