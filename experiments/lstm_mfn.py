"""Table III: lstm_mfn — LSTMs fused by a Memory Fusion Network (the proposed network).

The paper's layer sizes, loss and learning rate (cforce.configs.TABLE_III); ResNet101 backbones,
frozen (cached features). Train: python -m cforce.train --config experiments/lstm_mfn.py --workdir runs/lstm_mfn
"""

from cforce import configs


def get_config():
  return configs.base('lstm_mfn')
