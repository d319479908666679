"""The scene generator's draws, pinned: the same seed places the same objects, in the same order, and leaves
the generator where it left it, so a change to ``synth._scene`` that moves one random draw fails here. (Frames
are the scene cast by the sensor model; this pins what is independent of the platform's float rounding.)"""

from __future__ import annotations

import numpy as np
import pytest

from tadp.models.training.synth import _scene

# Recorded before the generator was split along its seams (version 6).
SCENES = {
    0: dict(
        kinds=['Car', 'Car', 'Car', 'Car', 'Car', 'Car', 'Car', 'Car', 'Car', 'Pedestrian', 'Pedestrian', 'Cyclist', 'Cyclist'],
        boxes=[
            [16.394901, -2.581737, -0.935571, 4.057001, 1.734251, 1.512005, 0.053961],
            [21.785396, -2.704821, -0.946063, 4.179298, 1.511588, 1.437362, 0.137233],
            [51.824287, -1.4146, -0.752293, 3.0, 1.668637, 1.44857, 0.044998],
            [59.847035, -1.217726, -0.720474, 3.062297, 1.619109, 1.417478, 0.037879],
            [45.370427, 2.097217, -0.666466, 4.246682, 1.563231, 1.552854, 1.561419],
            [52.557287, 2.583515, -0.649814, 3.467659, 1.68624, 1.489171, 1.653641],
            [14.289065, 1.679345, -0.75225, 3.433127, 1.653567, 1.734798, 3.18837],
            [16.588517, 16.751297, -0.435939, 4.03801, 1.709489, 1.462738, -2.513222],
            [35.917139, 9.243271, -0.296748, 4.345713, 1.600081, 1.82516, -1.668919],
            [26.936786, -4.306156, -0.7347, 0.530053, 0.587761, 1.576727, -2.685086],
            [21.580992, 4.638282, -0.511778, 0.610848, 0.540243, 1.730763, 0.20767],
            [30.029348, 3.329587, -0.659456, 1.749561, 0.618381, 1.685081, 3.174463],
            [32.590797, -2.655173, -0.751662, 1.72631, 0.697154, 1.707006, 0.032871],
        ],
        static=49, negatives=30, static_sum=2946.8271198363072,
        next_draw=0.5641320600178602),
    7: dict(
        kinds=['Car', 'Car', 'Car', 'Car', 'Car', 'Van', 'Car', 'Car', 'Car', 'Car', 'Car', 'Car', 'Car'],
        boxes=[
            [1.210828, -4.234993, -1.051964, 4.033461, 1.640541, 1.399734, -0.05063],
            [8.535516, -4.074387, -1.179589, 4.740179, 1.706226, 1.3621, 0.018696],
            [15.839451, -3.770617, -1.205699, 4.381435, 1.695309, 1.52662, 0.09315],
            [21.816154, -3.794203, -1.23996, 4.244042, 1.45539, 1.635943, 0.03788],
            [29.18732, -3.40184, -1.517222, 3.790336, 1.566795, 1.3, 3.175902],
            [36.628373, -3.008517, -1.116217, 5.362086, 2.137901, 2.322667, 3.220629],
            [55.170531, -2.907108, -1.903268, 3.582409, 1.43312, 1.3, 0.03285],
            [6.286433, 6.771798, -1.016931, 3.606951, 1.790271, 1.600936, -0.03652],
            [15.858999, 7.211121, -1.208163, 4.117958, 1.825225, 1.502458, -0.009228],
            [48.341085, 8.25789, -1.689996, 3.259139, 1.709431, 1.503227, -0.073965],
            [55.575668, 8.215132, -1.856142, 3.524266, 1.599541, 1.386235, 0.082995],
            [63.317631, 8.647753, -1.858198, 3.532832, 1.557849, 1.611663, -0.02826],
            [73.877338, 8.914145, -1.92519, 3.86337, 1.759056, 1.791343, 3.167717],
        ],
        static=86, negatives=40, static_sum=4883.040104916098,
        next_draw=0.05900016743630121),
}


@pytest.mark.parametrize("seed", sorted(SCENES))
def test_a_seed_places_the_same_scene_with_the_same_draws(seed):
    expected = SCENES[seed]
    rng = np.random.default_rng(seed)
    _, objects, static, negatives = _scene(rng)
    assert [o.kind for o in objects] == expected["kinds"]
    np.testing.assert_allclose(np.stack([o.box for o in objects]), expected["boxes"], rtol=0, atol=1e-6)
    assert (len(static), len(negatives)) == (expected["static"], expected["negatives"])
    assert float(np.sum(np.stack(static))) == pytest.approx(expected["static_sum"], rel=1e-9)
    assert rng.random() == expected["next_draw"]  # exactly as many draws, in the same order
