"""data/models/mlp_kernel.py: the kernel's tanh."""


import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

from volatility.data.models.mlp_kernel import tanh_approx  # noqa: E402


def test_the_kernels_tanh_is_as_accurate_as_float32_allows():
    x = np.linspace(-12, 12, 200_001, dtype=np.float32)
    error = np.abs(tanh_approx(x).astype(np.float64) - np.tanh(x.astype(np.float64)))
    assert error.max() < 5e-7
    far = tanh_approx(np.array([-50.0, 50.0, 1e30], np.float32))  # clipped arguments saturate
    np.testing.assert_allclose(far, [-1.0, 1.0, 1.0], atol=5e-7, rtol=0)
