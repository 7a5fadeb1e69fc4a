"""Recordings -> the prepared TFDS dataset (`python -m cforce.prepare` is the command).

For every recording under --raw (cforce.data.recording.list_recordings), per frame t:
  * shape: ViBe foreground (cforce.preprocess.vibe, initialised from the recording's background plate
    when it has one, else from frame 0) -> the frame masked by it, cropped/resized to S x S
    (cforce.preprocess.shape);
  * angle: tip angle relative to the tissue (cforce.preprocess.tip_angle) from the frame, the
    recording's meta mm_per_px and tissue_angle_deg;
  * flow: TV-L1 (cforce.preprocess.tvl1, paper parameters by default) from gray frame t-1 to t (zeros
    at t = 0), cropped/resized with the same window as the shape image, vectors rescaled to px of the
    S x S crop, encoded to uint8 (cforce.preprocess.flow_encoding, clip +-flow_bound px);
then writes cforce.data.dataset (one example per sequence; flow_stack L is metadata, stacking happens
at read time). These are the stages of the frame pipeline (`cforce.preprocess.stages`), which
`cforce.stream` runs frame by frame; a further registered stage joins with `stage_names`, and its
features are written beside these.

Speed: TV-L1 dominates. `flow_scale` < 1 computes it on frames resized by that factor (antialiased
bilinear) and is the one knob that trades accuracy for time; the default 1.0 is the paper's full
resolution. Every stage is jit-compiled once per frame size and runs frame by frame (TV-L1 per frame
pair), dispatched asynchronously; the flow runs in a second thread beside ViBe, the shape images and
the tip angles (the stages' groups). tools/profile_prepare.py times each stage.

Beam: with `beam` (`--beam`, pipeline options passed through `--beam_options`) the per-recording work
runs as an Apache Beam pipeline, one element per recording, and TFDS's Beam writer shards the
dataset, on the runner the options name: by default the DirectRunner with one worker process per CPU
core. The cache, the identity check and the dataset written are the same as without Beam.

Reruns: each recording's example is cached in <out>/cache/<name>-<key>.npz, the key hashing the
recording's bytes and every parameter, so an interrupted run resumes where it stopped; a finished
dataset whose metadata shows the same parameters and recordings is left alone. The dataset is built in
a hidden temp folder and renamed into place at the end, so an interrupted run never leaves one that
looks complete. The cache may be deleted at any time (--drop_cache deletes it after a build).

Homes: `params` (the parameter record, fingerprints), `compute` (one recording), `cache` (finished
examples), `beam` (the Beam path), `build` (the whole dataset).
"""

from cforce.preparation.beam import DEFAULT_BEAM_OPTIONS, beam_options
from cforce.preparation.build import prepare, prepare_like
from cforce.preparation.cache import CACHE_DIR
from cforce.preparation.compute import compute_example
from cforce.preparation.params import FORMAT, fingerprint, make_params

__all__ = ['CACHE_DIR', 'DEFAULT_BEAM_OPTIONS', 'FORMAT', 'beam_options', 'compute_example', 'fingerprint', 'prepare_like',
           'make_params', 'prepare']
