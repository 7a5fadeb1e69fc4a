"""Table III: gru_concat — late fusion by concatenation of the two streams' last gru layers.

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/gru_concat.py --workdir runs/gru_concat
"""

from cforce import configs


def get_config():
  return configs.base('gru_concat')
