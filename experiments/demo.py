"""The one-command demo: simulate, prepare, train an MFN, evaluate — a few minutes on a laptop CPU.

  python -m cforce.train --config experiments/demo.py --workdir runs/demo

simulates 24 short sequences of the 'small' preset into data/raw/demo, prepares them at 32 px (TV-L1 at
a quarter of the frame resolution), caches the features of a frozen, narrow ResNet18 (random init, no
weights to download), trains a scaled-down lstm_mfn and evaluates the best checkpoint on the 2 longest
+ 2 shortest sequences (runs/demo/eval/), beside the median and ridge baselines.

What differs from Table III, and why (measured on 48 simulated sequences, 4-fold CV; see README):
  * the shape moments join the tip angle in the shape stream (model.use_geometry): random-init
    backbone features carry no usable geometry (a ridge model on them is no better than the median);
  * angle and moments enter with their causal history (model.geometry_history: differences to the
    previous frames, the running extremes and the first frame) and reach the output through a linear
    path too (model.geometry_skip): the force shows as the deflection relative to the unloaded shape
    earlier in the sequence, and from a few dozen sequences the LSTMs memorise the sequences instead
    of learning that difference (CV test MAE 0.0290 N without, 0.0144 with history, 0.0122 with both;
    median 0.0344, ridge 0.0121);
  * every layer scaled down, weight decay and dropout: the paper's sizes learn a few dozen sequences
    by heart;
  * a warm-up + cosine schedule over 1000 steps at a peak of 3e-3 with gradient clipping, instead of
    40 epochs (120 steps) at a constant rate: that many steps is what it takes to fit.
On simulator seeds it was not tuned on (tools/check_learning.py, 32 sequences, 4-fold CV) it reaches
0.38× and 0.44× the median baseline's test MAE and 0.88× and 1.00× the ridge baseline's (seeds 21, 22).
"""

from cforce import configs


def get_config():
  c = configs.base('lstm_mfn')
  c.data.raw_dir = 'data/raw/demo'
  c.data.dir = 'data/prepared/demo'
  c.data.sim_preset = 'small'
  c.data.sim_num_sequences = 24
  c.data.image_size = 32
  c.data.flow_stack = 2
  c.data.flow_scale = 0.25
  c.data.paper_test_each = 2
  c.data.val_fraction = 0.2
  c.data.pad_multiple = 48          # the small preset's 20–40 frames: one padded length, one compile
  c.model.backbone.depth = 18
  c.model.backbone.width = 16
  c.model.use_geometry = True
  c.model.geometry_history = True
  c.model.geometry_skip = True
  c.model.shape_dense = 32
  c.model.flow_dense = 16
  c.model.shape_layers = (32, 16)
  c.model.flow_layers = (16,)
  c.model.mfn.d_attention = 16
  c.model.mfn.d_mem = 8
  c.model.mfn.hidden = 8
  c.model.head = (32,)
  c.model.dropout = 0.2
  c.optim.schedule = 'warmup_cosine'
  c.optim.learning_rate = 3e-3      # peak; Table III's constant 1e-4 needs far more steps than a demo has
  c.optim.warmup_steps = 50
  c.optim.clip_norm = 1.0
  c.optim.weight_decay = 0.1
  c.train.steps = 1000
  c.train.batch_size = 8
  c.train.eval_every = 10
  c.train.early_stopping_patience = 0  # the best validation checkpoint is kept; 2–4 validation
                                       # sequences are too few to stop on
  return c
