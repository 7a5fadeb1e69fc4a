"""The one-command demo: simulate, prepare, train an MFN, evaluate — minutes on a laptop CPU.

  python -m cforce.train --config experiments/demo.py --workdir runs/demo

simulates 16 short sequences of the 'small' preset into data/raw/demo, prepares them at 32 px (TV-L1 at
a quarter of the frame resolution), caches the features of a frozen, narrow ResNet18 (random init, no
weights to download), trains lstm_mfn with every layer scaled down from Table III, and evaluates the
best checkpoint on the 2 longest + 2 shortest sequences (runs/demo/eval/).
"""

from cforce import configs


def get_config():
  c = configs.base('lstm_mfn')
  c.data.raw_dir = 'data/raw/demo'
  c.data.dir = 'data/prepared/demo'
  c.data.sim_preset = 'small'
  c.data.sim_num_sequences = 16
  c.data.image_size = 32
  c.data.flow_stack = 2
  c.data.flow_scale = 0.25
  c.data.paper_test_each = 2
  c.data.val_fraction = 0.2
  c.data.pad_multiple = 48          # the small preset's 20–40 frames: one padded length, one compile
  c.model.backbone.depth = 18
  c.model.backbone.width = 16
  c.model.shape_dense = 128
  c.model.flow_dense = 64
  c.model.shape_layers = (64, 32, 16)
  c.model.flow_layers = (32, 16)
  c.model.mfn.d_attention = 32
  c.model.mfn.d_mem = 16
  c.model.mfn.hidden = 16
  c.model.head = (128, 64)
  c.optim.learning_rate = 1e-3      # Table III's 1e-4 needs far more epochs than a demo has
  c.train.epochs = 40
  c.train.batch_size = 4
  c.train.early_stopping_patience = 10
  return c
