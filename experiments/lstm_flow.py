"""Table III: lstm_flow — optical-flow stream only.

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/lstm_flow.py --workdir runs/lstm_flow
"""

from cforce import configs


def get_config():
  return configs.base('lstm_flow')
