"""Fixtures shared across test files."""

import pytest

import tinydata


@pytest.fixture(scope='session')
def simulated_small(tmp_path_factory):
  """5 simulated 'small' recordings (seed 4) in ROOT/raw, with truth, prepared at 16 px (flow stack 2,
  TV-L1 at 1/8 resolution) into ROOT/prepared; returns ROOT. Simulating and preparing take half a
  minute, so the tests that only read them share one copy."""
  root = tmp_path_factory.mktemp('simulated_small')
  tinydata.simulate_and_prepare(root, 5, seed=4)
  return root
