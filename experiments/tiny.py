"""Networks small enough for unit tests: a width-4 ResNet18 at 16 px and 4- to 16-unit layers.

`--config experiments/tiny.py:<network>` picks the Table-III network (default lstm_mfn). Point
data.dir at a dataset: python -m cforce.train --config experiments/tiny.py --workdir DIR
--config.data.dir=...
"""

from cforce import configs


def get_config(network: str = 'lstm_mfn'):
  c = configs.base(network or 'lstm_mfn')
  c.data.image_size = 16
  c.data.flow_stack = 2
  c.data.paper_test_each = 1
  c.data.val_fraction = 0.25
  c.data.pad_multiple = 8
  c.model.backbone.depth = 18
  c.model.backbone.width = 4
  c.model.shape_dense = 16
  c.model.flow_dense = 8
  c.model.shape_layers = (8, 4)
  c.model.flow_layers = (8, 4)
  c.model.mfn.d_attention = 8
  c.model.mfn.d_mem = 4
  c.model.mfn.hidden = 4
  c.model.head = (16, 8)
  c.model.transformer.mlp_dim = 2
  c.optim.learning_rate = 3e-3
  c.train.epochs = 3
  c.train.batch_size = 2
  c.train.early_stopping_patience = 0
  c.train.keep_checkpoints = 2
  c.sweep.alpha = (0.0, 10.0)
  c.sweep.beta = (2.75,)
  return c
