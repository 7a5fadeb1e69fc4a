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
  data.image_size [px], data.flow_stack (L flow fields stacked per input), data.flow_scale (TV-L1
                           resolution factor at prepare time; 1.0 = full frames as the paper),
                           data.tvl1 (cforce.preprocess.tvl1.tvl1_flow keyword overrides; {} = paper)
  data.split 'paper' | 'kfold', data.paper_test_each (4 longest + 4 shortest), data.num_folds,
  data.fold, data.val_fraction, data.pad_multiple [steps], data.bucket_batches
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
  train.evaluate (run the test-split evaluation when training ends)
  sweep.alpha, sweep.beta  the grid of `python -m cforce.sweep`
"""

from __future__ import annotations

import ml_collections

from cforce.models import estimator

# Table III: (loss, learning rate). "MAE+MSLE" is alpha 10, beta 2.75 (§III-G); "MAE" is alpha 0.
TABLE_III = {
    'lstm_shape': ('mae', 1e-3),
    'lstm_flow': ('mae', 1e-3),
    'lstm_concat': ('mae+msle', 1e-3),
    'lstm_mfn': ('mae+msle', 1e-4),
    'gru_shape': ('mae', 1e-4),
    'gru_flow': ('mae', 1e-4),
    'gru_concat': ('mae', 1e-4),
    'transformer_shape': ('mae', 1e-4),
    'transformer_flow': ('mae', 1e-4),
    'transformer_concat': ('mae+msle', 1e-4),
}


def base(name: str) -> ml_collections.ConfigDict:
  """The paper's configuration of Table-III network `name`."""
  loss, lr = TABLE_III[name]
  c = ml_collections.ConfigDict()
  c.seed = 0

  c.data = ml_collections.ConfigDict()
  c.data.raw_dir = ''
  c.data.dir = ''
  c.data.sim_preset = 'paper'
  c.data.sim_num_sequences = 0
  c.data.sim_seed = 0
  c.data.image_size = 224
  c.data.flow_stack = 10
  c.data.flow_scale = 1.0
  c.data.tvl1 = ml_collections.ConfigDict()  # TV-L1 overrides at prepare time ({} = Table II)
  c.data.split = 'paper'
  c.data.paper_test_each = 4
  c.data.num_folds = 5
  c.data.fold = 0
  c.data.val_fraction = 0.15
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

  c.sweep = ml_collections.ConfigDict()
  c.sweep.alpha = (0.0, 1.0, 10.0, 100.0)
  c.sweep.beta = (1.5, 2.75, 5.0)
  return c
