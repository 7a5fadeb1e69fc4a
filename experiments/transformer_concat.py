"""Table III: transformer_concat — late fusion by concatenation of the two streams' last transformer layers.

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/transformer_concat.py --workdir runs/transformer_concat
"""

from cforce import configs


def get_config():
  return configs.base('transformer_concat')
