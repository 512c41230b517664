"""Property tests of the public surface beyond the Frenet transform (`test_frenet_arguments.py`):
random valid inputs agree with a float64 numpy reference, random invalid ones raise an error
that names the argument."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sdwrap


def _reference(traj, probs, gt, gt_valid, mode_mask):
    """minADE, minFDE, MR1 (2 m) in float64, loops as the definitions read."""
    steps = np.flatnonzero(gt_valid)
    modes = np.flatnonzero(mode_mask)
    if not len(steps) or not len(modes):
        return np.nan, np.nan, np.nan
    err = np.linalg.norm(traj.astype(np.float64) - gt.astype(np.float64), axis=-1)
    ade = np.array([err[k, steps].mean() for k in modes])
    fde = np.array([err[k, steps[-1]] for k in modes])
    top = modes[np.argmax(probs[modes])]
    return ade.min(), fde.min(), float(err[top, steps[-1]] > 2.0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_random_valid_metric_inputs_agree_with_a_float64_reference(seed):
    rng = np.random.default_rng(seed)
    # Fixed shapes (eager ops compile per shape); the masks make the edge cases, down to
    # scenes with no valid step or mode.
    b, k, t = 4, 6, 30
    gt = np.cumsum(rng.normal(0, 1.5, (b, t, 2)), axis=1).astype(np.float32)
    traj = (gt[:, None] + rng.normal(0, 3.0, (b, k, t, 2))).astype(np.float32)
    gt_valid = rng.random((b, t)) < rng.choice([0.0, 0.1, 0.8, 1.0], (b, 1))
    mode_mask = rng.random((b, k)) < rng.choice([0.0, 0.3, 0.8, 1.0], (b, 1))
    probs = rng.dirichlet(np.ones(k), size=b).astype(np.float32)
    got = (
        np.asarray(sdwrap.min_ade(traj, gt, gt_valid, mode_mask)),
        np.asarray(sdwrap.min_fde(traj, gt, gt_valid, mode_mask)),
        np.asarray(sdwrap.miss_rate_top1(traj, probs, gt, gt_valid, mode_mask)),
    )
    for i in range(b):
        want = _reference(traj[i], probs[i], gt[i], gt_valid[i], mode_mask[i])
        for name, value, ref in zip(("minADE", "minFDE", "MR1"), got, want, strict=True):
            if np.isnan(ref):
                assert np.isnan(value[i]), (name, i)
            elif name == "MR1":
                # A float32 endpoint error within rounding of the threshold may round either way.
                err = np.linalg.norm(traj[i, :, -1] - gt[i, -1], axis=-1)
                if not np.any(np.abs(err - 2.0) < 1e-4):
                    assert value[i] == ref, (name, i)
            else:
                np.testing.assert_allclose(value[i], ref, rtol=1e-5, atol=1e-4, err_msg=name)


_BAD_METRIC_CALLS = {
    "trajectories": lambda k, t: dict(traj=(k, t, 3)),
    "gt": lambda k, t: dict(gt=(t + 1, 2)),
    "gt_valid": lambda k, t: dict(gt_valid=(t + 2,)),
    "mode_mask": lambda k, t: dict(mode_mask=(k + 1,)),
}


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(_BAD_METRIC_CALLS)), st.integers(1, 6), st.integers(1, 30))
def test_random_invalid_metric_shapes_name_the_argument(name, k, t):
    shapes = dict(traj=(k, t, 2), gt=(t, 2), gt_valid=(t,), mode_mask=(k,))
    shapes.update(_BAD_METRIC_CALLS[name](k, t))
    args = {n: np.zeros(s, bool if n.endswith(("valid", "mask")) else np.float32)
            for n, s in shapes.items()}  # fmt: skip
    with pytest.raises(ValueError, match=rf"^{name} ha"):
        sdwrap.min_ade(args["traj"], args["gt"], args["gt_valid"], args["mode_mask"])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["nan", "inf", "repeat", "shape"]))
def test_random_bad_centrelines_are_named_by_validate(seed, fault):
    rng = np.random.default_rng(seed)
    n, m = rng.integers(1, 4), rng.integers(3, 20)
    lines = np.cumsum(rng.uniform(0.5, 2.0, (n, m, 2)), axis=1)
    sdwrap.validate(lines)  # the clean batch passes
    bad, i, j = lines.copy(), rng.integers(n), rng.integers(m)
    if fault in ("nan", "inf"):
        bad[i, j, rng.integers(2)] = np.nan if fault == "nan" else np.inf
        match = rf"centrelines\[{i}\]\[{j}, \d\] is {fault}"
    elif fault == "repeat":
        bad[i] = bad[i, :1]  # every vertex the same point
        match = rf"centrelines\[{i}\] has 1 distinct valid point"
    else:
        bad = bad[..., :1]
        match = r"centrelines has shape"
    with pytest.raises(sdwrap.InputError, match=match):
        sdwrap.validate(bad)


def test_the_public_surface_resolves_and_shadows_no_submodule():
    """Every name of `__all__` is importable and public by name, once, and none of them hides
    a submodule (`from sdwrap import aggregate` must stay the module)."""
    import pkgutil

    names = sdwrap.__all__
    assert len(names) == len(set(names))
    assert all(not n.startswith("_") and hasattr(sdwrap, n) for n in names)
    submodules = {m.name for m in pkgutil.iter_modules(sdwrap.__path__)}
    assert not set(names) & submodules
    for wanted in ("wrap_predict", "greedy_sampling", "find_centrelines", "perturb_scene",
                   "prediction_metrics", "Model", "frame_of_training_centreline"):  # fmt: skip
        assert wanted in names
