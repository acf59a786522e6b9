"""Min-max normaliser: [-1, 1] range, exact inverse, constant dims, exact serialisation."""

import json

import numpy as np
import torch

from services.policy.diffusion.normalizer import MinMaxNormalizer, PolicyNormalizer


def _data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 6)).astype(np.float32) * np.array([1, 10, 0.01, 3, 1, 1], np.float32)
    x[:, 4] = 0.0  # padded slot, as in Meta-World's observation
    x[:, 5] = 2.5  # constant non-zero
    return x


def test_fit_maps_to_unit_range_and_round_trips():
    x = _data()
    n = MinMaxNormalizer.fit(x)
    y = n.normalize(x)
    assert y.dtype == np.float32
    live = slice(0, 4)
    np.testing.assert_allclose(y[:, live].min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(y[:, live].max(0), 1.0, atol=1e-6)
    np.testing.assert_allclose(n.unnormalize(y), x, rtol=1e-5, atol=1e-5)


def test_constant_dims_centre_on_zero_with_unit_scale():
    n = MinMaxNormalizer.fit(_data())
    y = n.normalize(np.array([[0, 0, 0, 0, 0.0, 2.5], [0, 0, 0, 0, 1.0, 3.5]], np.float32))
    np.testing.assert_allclose(y[0, 4:], 0.0)
    np.testing.assert_allclose(y[1, 4:], 1.0)  # unseen values shift by 1:1 instead of blowing up


def test_torch_and_numpy_agree():
    x = _data()
    n = MinMaxNormalizer.fit(x)
    t = torch.from_numpy(x)
    np.testing.assert_array_equal(n.normalize(t).numpy(), n.normalize(x))
    np.testing.assert_array_equal(n.unnormalize(n.normalize(t)).numpy(), n.unnormalize(n.normalize(x)))


def test_serialisation_is_exact():
    x = _data()
    pn = PolicyNormalizer(state=MinMaxNormalizer.fit(x), action=MinMaxNormalizer.fit(x[:, :3] * 0.3))
    back = PolicyNormalizer.from_dict(json.loads(json.dumps(pn.to_dict())))
    for a, b in [(pn.state, back.state), (pn.action, back.action)]:
        np.testing.assert_array_equal(a.min, b.min)
        np.testing.assert_array_equal(a.max, b.max)
        np.testing.assert_array_equal(a.normalize(x[:, : a.dim]), b.normalize(x[:, : b.dim]))


def test_identity():
    pn = PolicyNormalizer.identity(3, 2)
    v = np.array([[-1.0, 0.3, 1.0]], np.float32)
    np.testing.assert_allclose(pn.state.normalize(v), v, atol=1e-7)
