"""Table III: lstm_concat — late fusion by concatenation of the two streams' last lstm layers.

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/lstm_concat.py --workdir runs/lstm_concat
"""

from cforce import configs


def get_config():
  return configs.base('lstm_concat')
