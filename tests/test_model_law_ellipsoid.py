# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""The model-based SILC law on the half ellipsoid, whose path turns 67 degrees every layer.

``pbf tune``'s loop with the demo's parameters: the model law, the paper's P-type and the
open loop, 100 layers each. The lines: the edge-average error over layers 15-99 at least
85 % below the open loop's, and over layers 80-99 (where the paper says vertical learning
fails, a new layer's edge no longer lying on the previous one's) at most half the P-type's.
"""

import os

import numpy as np
from pbf_core.run_config import RunConfig
from pbf_tools import tune
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def ellipsoid_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('model_law_ellipsoid')
    sections = {'model': {'silc': {'law': 'model'}}, 'p': {'silc': {'law': 'p'}},
                'open': {'run': {'open_loop': True}}}
    runs = [(label, tmp / label, RunConfig.from_mapping(s, part='half_ellipsoid', check=True))
            for label, s in sections.items()]
    out = tune.run_all(runs, jobs=os.cpu_count() or 1)      # pbf tune's worker processes
    return out['model'], out['p'], out['open']


def test_half_ellipsoid_model_law_beats_the_open_loop_and_the_p_type(ellipsoid_runs):
    model, p_type, open_loop = ellipsoid_runs
    ref = model['reference']

    def edge_error(summary, first, last):
        return np.mean([abs(row['y_edge'] - ref) for row in summary['layers']
                        if first <= row['layer'] <= last and row.get('y_edge') is not None])
    assert edge_error(model, 15, 99) <= 0.15 * edge_error(open_loop, 15, 99)
    # where vertical learning fails (a new layer's edge no longer on the previous one's)
    assert edge_error(model, 80, 99) <= 0.5 * edge_error(p_type, 80, 99)
