"""The fields every experiment shares; experiments/<name>.py adds what makes its Table-III row.

`base(name)` returns a complete `ml_collections.ConfigDict` for one of the ten networks, with the
model section from `cforce.models.estimator.default_model_config(name)` (the paper's layer sizes) and
the paper's loss and learning rate for that row (Table III). Fields (units in brackets):

  seed                     PRNG seed of initialisation, shuffling, dropout and data splits
  data.raw_dir             recordings folder; '' = data/raw/<sim_preset>-seed<sim_seed>
  data.dir                 prepared dataset; '' = data/prepared/<sim_preset>-seed<sim_seed>-s<image_size>
                           (built on demand: simulate into raw_dir when it holds no recordings,
                           then `cforce.prepare.prepare(raw_dir, dir, ...)`)
  data.sim_preset, data.sim_num_sequences (0 = the preset's), data.sim_seed
  data.sim_world           the simulated world (cforce.data.worlds: 'prb', cforce.data.sim's
                           pseudo-rigid-body catheter; 'rod', the Cosserat rod of cforce.data.rod);
                           another than 'prb' joins the default folder names (…-rod)
  data.sim_rig             the simulated rig (cforce.data.sim.rig.NAMED: 'nominal', a render shift
                           such as 'lighting', a mechanics shift such as 'stiff'); data.sim_randomize
                           draws a rig per sequence instead (domain randomisation). Either joins the
                           default folder names (…-rig<name>, …-randomized)
  data.image_size [px], data.flow_stack (L flow fields stacked per input), data.flow_scale (TV-L1
                           resolution factor at prepare time; 1.0 = full frames as the paper),
                           data.tvl1 (cforce.preprocess.tvl1.tvl1_flow keyword overrides; {} = paper),
                           data.links (the links stage's catheter: windows_mm, the straight stretches
                           of its two long links in mm behind the electrode's centre, and
                           electrode_length_mm; {} = the simulated catheter's)
  data.split 'paper' | 'kfold', data.paper_test_each (4 longest + 4 shortest), data.num_folds,
  data.fold, data.val_fraction, data.pad_multiple [steps], data.bucket_batches,
  data.train_sequences     > 0: train on that many of the training split's sequences (learning curves)
  data.features_dir        cached frozen-backbone features; '' = <data.dir>/features
  model.*                  see cforce.models.estimator; model.flow_stack follows data.flow_stack;
                           model.backbone.weights / weights_flow: converted ResNet folders;
                           model.standardize: z-score tip angle, cached features and force with the
                           training split's statistics, saved in the checkpoint (`stats` collection)
  loss.kind 'mae'|'mse', loss.alpha, loss.beta [N]      (cforce.losses)
  optim.learning_rate, optim.b1, optim.b2               (Adam)
  optim.schedule 'constant'|'warmup_cosine', optim.warmup_steps, optim.clip_norm, optim.weight_decay
  train.epochs or train.steps, train.batch_size [sequences], train.eval_every [epochs],
  train.early_stopping_patience [epochs, 0 = off], train.keep_checkpoints, train.log_train_mae,
  train.window [frames; random training windows, 0 = whole sequences],
  train.evaluate (run the test-split evaluation when training ends),
  train.init_from          a run directory to start from (fine-tuning a run on new recordings): its
                           parameters from train.init_checkpoint ('best', 'latest' or a step), a fresh
                           optimiser; train.init_stats 'source' keeps its standardisation statistics
                           (the network starts as exactly that network), 'data' re-estimates them on
                           this run's training split (inputs of another scale on a new rig);
                           train.init_linear 'refit' starts the linear path (model.geometry_skip) at
                           the ridge fit of this run's training split instead of the source's (a
                           catheter that deflects otherwise for the same force), 'source' keeps it
  train.devices            data-parallel over this many devices (0 = every device JAX sees; the batch
                           is split along its sequences, cforce.parallel)
  interval.level           nominal coverage of the per-frame interval written beside every estimate
  interval.method          'neighbours' (width follows the error of the calibration frames whose
                           estimates lie nearest), 'scaled' (a linear function of |estimate| and the
                           out-of-distribution score), 'constant' or 'off': split-conformal
                           calibration over whole sequences (cforce.calibration); the point estimate
                           is the same under every choice
  interval.scale_fraction  how much of the least-squares scale 'neighbours' and 'scaled' keep, the rest
                           being the constant band's (0.5; 1: the fit alone, 0: a constant band): the
                           fitted weights are noisy (tools/probe_interval.py)
  interval.calibration     what the interval is calibrated on: 'validation' (the validation
                           sequences) or 'crossfit' (every training sequence, estimated by one of
                           interval.crossfit_folds sub-models trained without it, cforce.crossfit:
                           that many more trainings, once per run)
  sweep.alpha, sweep.beta  the grid of `python -m cforce.sweep`
"""

from __future__ import annotations

import ml_collections

from cforce.models import estimator

def base(name: str) -> ml_collections.ConfigDict:
  """The paper's configuration of Table-III network `name` (its row of `estimator.TABLE_III`)."""
  if name not in estimator.TABLE_III:
    estimator.default_model_config(name)  # the one-line error naming the networks
  row = estimator.TABLE_III[name]
  loss, lr = row['loss'], row['lr']
  c = ml_collections.ConfigDict()
  c.seed = 0

  c.data = ml_collections.ConfigDict()
  c.data.raw_dir = ''
  c.data.dir = ''
  c.data.sim_preset = 'paper'
  c.data.sim_num_sequences = 0
  c.data.sim_seed = 0
  c.data.sim_world = 'prb'
  c.data.sim_rig = 'nominal'
  c.data.sim_randomize = False
  c.data.image_size = 224
  c.data.flow_stack = 10
  c.data.flow_scale = 1.0
  c.data.tvl1 = ml_collections.ConfigDict()  # TV-L1 overrides at prepare time ({} = Table II)
  c.data.links = ml_collections.ConfigDict()  # the links reading's catheter ({} = the simulated one)
  c.data.split = 'paper'
  c.data.paper_test_each = 4
  c.data.num_folds = 5
  c.data.fold = 0
  c.data.val_fraction = 0.15
  c.data.train_sequences = 0
  c.data.pad_multiple = 32
  c.data.bucket_batches = 4
  c.data.features_dir = ''

  c.model = estimator.default_model_config(name)
  # The paper fine-tunes ImageNet / UCF101 ResNet101s; on a CPU the frozen backbone (features
  # computed once, cforce.models.features) is what trains in minutes. False fine-tunes.
  c.model.backbone.frozen = True
  c.model.backbone.weights = ''       # converted ImageNet weights (tools/convert_resnet.py); '' = random
  c.model.backbone.weights_flow = ''  # UCF101 flow weights; '' = `weights` with conv1 inflated to 2L
  c.model.flow_stack = c.data.get_ref('flow_stack')

  c.loss = ml_collections.ConfigDict()
  c.loss.kind = 'mae'
  c.loss.alpha = 10.0 if loss == 'mae+msle' else 0.0
  c.loss.beta = 2.75

  c.optim = ml_collections.ConfigDict()
  c.optim.learning_rate = lr
  c.optim.b1 = 0.9
  c.optim.b2 = 0.999
  c.optim.schedule = 'constant'     # the paper's; 'warmup_cosine' for short runs (cforce.training.schedule)
  c.optim.warmup_steps = 0
  c.optim.clip_norm = 0.0           # global-norm gradient clipping, 0 = off
  c.optim.weight_decay = 0.0        # > 0: AdamW

  c.train = ml_collections.ConfigDict()
  c.train.epochs = 100
  c.train.steps = 0                 # > 0: train this many steps (rounded up to epochs) instead
  c.train.eval_every = 1            # epochs between validation / checkpoint / log line
  c.train.log_train_mae = True      # the training split's MAE in every log line (learning curves)
  c.train.window = 0                # > 0: train on random windows of this many frames (augmentation)
  c.train.batch_size = 8
  c.train.early_stopping_patience = 15
  c.train.keep_checkpoints = 3
  c.train.evaluate = True
  c.train.devices = 0
  c.train.init_from = ''            # a run directory: start from its parameters (fine-tuning)
  c.train.init_checkpoint = 'best'  # which of its checkpoints: 'best', 'latest' or a step
  c.train.init_linear = 'source'    # 'source': its linear path; 'refit': the ridge fit on this run's data
  c.train.init_stats = 'source'     # 'source': its standardisation statistics; 'data': this run's

  c.interval = ml_collections.ConfigDict()
  c.interval.level = 0.9            # nominal coverage of the interval in predictions.csv and the stream
  c.interval.method = 'neighbours'  # 'neighbours' | 'scaled' | 'constant' | 'off' (cforce.calibration)
  c.interval.scale_fraction = 0.5   # of the fitted scale's variation that the interval keeps
  c.interval.calibration = 'validation'  # 'validation' | 'crossfit' (cforce.crossfit)
  c.interval.crossfit_folds = 4     # sub-models of 'crossfit'

  c.sweep = ml_collections.ConfigDict()
  c.sweep.alpha = (0.0, 1.0, 10.0, 100.0)
  c.sweep.beta = (1.5, 2.75, 5.0)
  return c


def small(name: str) -> ml_collections.ConfigDict:
  """Table-III network `name` sized to train in about a minute on a laptop CPU, on the 'small' preset.

  What differs from `base(name)`, and why (measured on 48 simulated sequences, 4-fold CV; see the
  README and docs/results.md):
    * 32 px images, 2 stacked flow fields, TV-L1 at a quarter of the frame resolution; a frozen,
      width-16 ResNet18 per stream (random init: no weights to download);
    * networks that see the shape take the shape moments beside the tip angle (model.use_geometry), with
      their causal history (model.geometry_history) and a linear path to the output
      (model.geometry_skip, started at the training split's ridge fit: model.geometry_skip_init):
      random-init backbone features carry no usable geometry, and from a few dozen
      sequences the recurrent layers memorise them instead of learning the deflection relative to the
      unloaded shape earlier in the sequence. They also read the joints' bending off the tube's edges
      (model.use_links, `cforce.preprocess.links`): on unseen simulator seeds a linear model on the
      moments alone stays near twice the true-configuration oracle. The moments then leave
      (model.use_moments=False): beside the links reading they only add columns to overfit (the
      demo's lstm_mfn, 4-fold CV at seeds 107/108, with the renderer before its electrode fix:
      0.0086/0.0083 N without them, 0.0103/0.0100 N with; the oracle 0.0069/0.0075). Flow-only
      networks get none of this: they see flow alone;
    * every layer scaled down (the only stream of a single-modality network gets the shape stream's
      sizes), weight decay and dropout: the paper's sizes learn a few dozen sequences by heart;
    * a warm-up + cosine schedule over 1000 steps at a peak of 3e-3 with gradient clipping, for every
      row, instead of Table III's constant rates over 40 epochs (about 120 steps here): that many steps
      is what it takes to fit. The loss (MAE or MAE+MSLE) stays the row's.
  """
  c = base(name)
  d = c.data
  d.sim_preset = 'small'
  d.image_size = 32
  d.flow_stack = 2
  d.flow_scale = 0.25
  d.paper_test_each = 2
  d.val_fraction = 0.2
  d.pad_multiple = 48          # the small preset's 20–40 frames: one padded length, one compile
  m = c.model
  m.backbone.depth = 18
  m.backbone.width = 16
  has_shape = 'shape' in m.modalities
  m.use_geometry = m.geometry_history = m.geometry_skip = m.use_links = has_shape
  m.use_moments = False  # the links reading and the tip angle without the shape moments (docstring)
  m.geometry_skip_init = 'ridge' if has_shape else 'random'
  fused = len(m.modalities) > 1
  m.shape_dense, m.shape_layers = 32, (32, 16)
  m.flow_dense, m.flow_layers = (16, (16,)) if fused else (32, (32, 16))
  m.mfn.d_attention = 16
  m.mfn.d_mem = 8
  m.mfn.hidden = 8
  m.head = (32,)
  m.dropout = 0.2
  o = c.optim
  o.schedule = 'warmup_cosine'
  o.learning_rate = 3e-3      # peak; Table III's constant 1e-4 needs far more steps than this has
  o.warmup_steps = 50
  o.clip_norm = 1.0
  o.weight_decay = 0.1
  t = c.train
  t.steps = 1000
  t.batch_size = 8
  t.eval_every = 10
  t.early_stopping_patience = 0  # the best validation checkpoint is kept; a few validation
                                 # sequences are too few to stop on
  # A few validation sequences are also too few to calibrate on: the interval is calibrated on
  # every training sequence's out-of-fold estimate, at 4 more trainings of a minute or less.
  c.interval.calibration = 'crossfit'
  return c


# Fields added after runs were first saved, with the value an older run was trained with where that
# differs from today's default: such a run resumes, evaluates and streams as it was trained.
SAVED_BEFORE = {'model.standardize': False, 'model.use_links': False, 'model.geometry_skip_init': 'random'}


def complete(saved: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A saved run's config with every field it lacks filled in: from `SAVED_BEFORE`, else with today's
  default of its network (`base`). The one place where a field added later gets its value for older
  runs, so the code reads every field directly."""
  name = saved.get('model', {}).get('name')
  if name not in estimator.TABLE_III:
    return saved
  out = base(name).to_dict()

  def overlay(dst, src):
    for k, v in src.items():
      if isinstance(v, dict) and isinstance(dst.get(k), dict):
        overlay(dst[k], v)
      else:
        dst[k] = v

  for dotted, value in SAVED_BEFORE.items():
    section, _, field = dotted.rpartition('.')
    if field not in _section(saved.to_dict(), section):
      _section(out, section)[field] = value
  overlay(out, saved.to_dict())
  return ml_collections.ConfigDict(out)


def _section(d: dict, dotted: str) -> dict:
  for part in filter(None, dotted.split('.')):
    d = d.setdefault(part, {})
  return d
