"""Table III: gru_flow — optical-flow stream only.

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/gru_flow.py --workdir runs/gru_flow
"""

from cforce import configs


def get_config():
  return configs.base('gru_flow')
