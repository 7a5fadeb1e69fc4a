"""The one-command demo: simulate, prepare, train an MFN, evaluate — a few minutes on a laptop CPU.

  python -m cforce.train --config experiments/demo.py --workdir runs/demo

simulates 24 short sequences of the 'small' preset into data/raw/demo, prepares them at 32 px (TV-L1 at
a quarter of the frame resolution), caches the features of a frozen, narrow ResNet18 (random init, no
weights to download), trains a scaled-down lstm_mfn and evaluates the best checkpoint on the 2 longest
+ 2 shortest sequences (runs/demo/eval/), beside the median and ridge baselines.

The sizes, inputs and schedule are `cforce.configs.small('lstm_mfn')`. What differs from Table III,
and why (measured on 48 simulated sequences, 4-fold CV; see README):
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
  c = configs.small('lstm_mfn')
  c.data.raw_dir = 'data/raw/demo'
  c.data.dir = 'data/prepared/demo'
  c.data.sim_num_sequences = 24
  return c
