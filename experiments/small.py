"""Any Table-III network at CPU size: `--config experiments/small.py:<network>` (default lstm_mfn).

The sizes, inputs and schedule are `cforce.configs.small` (see its docstring for what differs from
the paper and why). Data: the 'small' simulator preset, seed 0, simulated and prepared on demand.

  python -m cforce.train --config experiments/small.py:gru_concat --workdir runs/small-gru_concat
"""

from cforce import configs


def get_config(network: str = 'lstm_mfn'):
  return configs.small(network or 'lstm_mfn')
