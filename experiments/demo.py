"""The one-command demo: simulate, prepare, train an MFN, evaluate — a few minutes on a laptop CPU.

  python -m cforce.train --config experiments/demo.py --workdir runs/demo
  python -m cforce.train --config experiments/demo.py:rod --workdir runs/demo-rod   # the rod world

The second simulates the continuous-rod world (cforce.data.rod: PyElastica and Mitsuba 3, `pip install
-e '.[rod]'`) into data/raw/demo-rod instead, and trains the same network there.

simulates 40 short sequences of the 'small' preset into data/raw/demo, prepares them at 32 px (TV-L1 at
a quarter of the frame resolution), caches the features of a frozen, narrow ResNet18 (random init, no
weights to download), trains a scaled-down lstm_mfn and evaluates the best checkpoint on the 2 longest
+ 2 shortest sequences (runs/demo/eval/), beside the median and ridge baselines, with a calibrated
interval around every estimate (cforce.calibration, calibrated on every training sequence's
out-of-fold estimate: cforce.crossfit). About 5 minutes on a 2-core CPU.

The sizes, inputs and schedule are `cforce.configs.small('lstm_mfn')`. What differs from Table III,
and why (measured on 48 simulated sequences, 4-fold CV; see README):
  * the links reading (`cforce.preprocess.links`: the joints' bending read off the tube's sub-pixel
    edges, and the tissue angle) joins the tip angle in the shape stream (model.use_geometry,
    model.use_links): random-init backbone features carry no usable geometry (a ridge model on them
    is no better than the median), and the shape moments do not resolve the hundredths of a degree
    of joint bending that the force shows in; beside the reading they only add inputs to overfit,
    so they stay out (model.use_moments=False);
  * these enter with their causal history (model.geometry_history: differences to the previous
    frames, the running extremes and the first frame) and reach the output through a linear path
    too (model.geometry_skip), which starts at the ridge fit of the training split
    (model.geometry_skip_init='ridge'): the force shows as the deflection relative to the unloaded
    shape earlier in the sequence, and from a few dozen sequences the LSTMs memorise the sequences
    instead of learning that difference;
  * every layer scaled down, weight decay and dropout: the paper's sizes learn a few dozen sequences
    by heart;
  * a warm-up + cosine schedule over 1000 steps at a peak of 3e-3 with gradient clipping, instead of
    40 epochs (120 steps) at a constant rate: that many steps is what it takes to fit.
On ten simulator seeds it was not developed on (113–122; README, "What the demo learns"), over
4-fold CV, it reaches 1.04–1.49× the true-configuration oracle (1.21× on average), 0.56–0.82× the ridge
baseline and 0.25–0.37× the median.
40 sequences rather than 24: with 24, six seeds gave 1.13–1.89× the oracle (mean 1.47×).
"""

from cforce import configs


def get_config(world: str = 'prb'):
  """world: 'prb' (cforce.data.sim, the default) or 'rod' (cforce.data.rod), as `demo.py:rod`."""
  c = configs.small('lstm_mfn')
  suffix = '' if world == 'prb' else f'-{world}'
  c.data.sim_world = world
  c.data.raw_dir = f'data/raw/demo{suffix}'
  c.data.dir = f'data/prepared/demo{suffix}'
  c.data.sim_num_sequences = 40
  return c
