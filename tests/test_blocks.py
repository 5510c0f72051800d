"""EKF-SLAM on growing leading blocks of slots (`EKFSLAM(blocks=...)`, `run_filter`'s phases)
against the same filter on the whole state: every output equal, under vmap too."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js

BLOCKS = (4, 8)


@pytest.fixture(scope="module")
def course(webmap):
    data = js.simulate(jr.key(5), webmap)
    return jax.tree.map(lambda a: a[:300], data.measurements)


def assert_same(a, b, atol=1e-11):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert x.shape == y.shape
        if jnp.issubdtype(x.dtype, jnp.floating):
            np.testing.assert_allclose(x, y, rtol=0, atol=atol)
        else:
            np.testing.assert_array_equal(x, y)


def _sub_jaxprs(params):
    """The jaxprs among an equation's parameters (``jax.extend.core.jaxprs_in_params`` of
    newer jax, written out so that the test runs on the oldest supported one too)."""
    for v in params.values():
        for x in v if isinstance(v, tuple | list) else (v,):
            if hasattr(x, "eqns"):  # a Jaxpr
                yield x
            elif hasattr(x, "jaxpr") and hasattr(x.jaxpr, "eqns"):  # a ClosedJaxpr
                yield x.jaxpr


def count(jaxpr, primitive="while"):
    """The number of `primitive` equations in a jaxpr and its sub-jaxprs."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == primitive
        for sub in _sub_jaxprs(eqn.params):
            n += count(sub, primitive)
    return n


@pytest.mark.parametrize(
    "kw",
    [
        dict(association="nn"),
        pytest.param(dict(association="known", form="joseph"), marks=pytest.mark.slow),
        pytest.param(dict(association="jcbb", linearization="fej"), marks=pytest.mark.slow),
        pytest.param(
            dict(association="nn", iterations=2, update_mode="sequential"), marks=pytest.mark.slow
        ),
    ],
    ids=["nn", "known-joseph", "jcbb-fej", "iekf-sequential"],
)
def test_leading_blocks_give_the_full_filter(webmap, course, kw):
    full = js.EKFSLAM.from_scenario(webmap, **kw)
    grow = js.EKFSLAM.from_scenario(webmap, blocks=BLOCKS, **kw)
    save = js.SaveAt(state=True)
    a = js.run_filter(full, webmap.noise(), course, saveat=save)
    b = js.run_filter(grow, webmap.noise(), course, saveat=save)
    # The run crosses every block: the last phase (full capacity) is reached.
    assert int(a.final_state.active.sum()) + course.z.shape[1] > BLOCKS[-1]
    assert_same(
        (a.pose, a.pose_cov, a.info, a.final_state), (b.pose, b.pose_cov, b.info, b.final_state)
    )
    assert_same(a.states, b.states)


def test_one_while_loop_per_phase_and_none_without_blocks(webmap, course):
    def whiles(filt):
        jaxpr = jax.make_jaxpr(lambda m: js.run_filter(filt, webmap.noise(), m).pose)(course)
        return count(jaxpr.jaxpr)

    plain = js.EKFSLAM.from_scenario(webmap)
    assert whiles(plain) == 0
    assert whiles(js.EKFSLAM.from_scenario(webmap, blocks=BLOCKS)) == len(BLOCKS) + 1


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
@pytest.mark.parametrize("axis_name", [js.RUN_AXIS, None], ids=["named", "unnamed"])
def test_blocks_under_vmap_equal_separate_runs(webmap, axis_name):
    """Named runs axis: one phase schedule for the batch (the largest need); unnamed: each run
    its own. Both give every run's own full-filter result."""
    keys = jr.split(jr.key(3), 2)
    data = jax.vmap(js.simulate, (0, None))(keys, webmap)
    meas = jax.tree.map(lambda a: a[:, :150], data.measurements)
    full = js.EKFSLAM.from_scenario(webmap)
    grow = js.EKFSLAM.from_scenario(webmap, blocks=(5,))
    run = lambda f: lambda m: js.run_filter(f, webmap.noise(), m)  # noqa: E731
    a = jax.vmap(run(full))(meas)
    b = jax.vmap(run(grow), axis_name=axis_name)(meas)
    # Named: each phase's loop condition takes the batch's largest need (one schedule).
    jaxpr = jax.make_jaxpr(jax.vmap(run(grow), axis_name=axis_name))(meas).jaxpr
    assert count(jaxpr, "pmax") == (1 if axis_name else 0)
    assert_same((a.pose_cov, a.info, a.final_state), (b.pose_cov, b.info, b.final_state))


@pytest.mark.slow
def test_montecarlo_with_blocks_equals_without(webmap):
    full = js.EKFSLAM.from_scenario(webmap)
    grow = js.EKFSLAM.from_scenario(webmap, blocks=3)
    assert grow.blocks == (18, 35, 53)
    kw = dict(runs=4, key=jr.key(0), chunk_size=4)
    a = js.montecarlo(full, webmap.noise(), webmap, **kw)
    b = js.montecarlo(grow, webmap.noise(), webmap, **kw)
    sa, sb = a.summary(), b.summary()
    for k, v in sa.items():
        if isinstance(v, float) and "second" not in k:
            assert sb[k] == pytest.approx(v, rel=1e-10, abs=1e-12), k


@pytest.mark.parametrize("association", [pytest.param("nn", marks=pytest.mark.slow), "known"])
def test_capacity_overflow_with_blocks_is_reported_the_same(webmap, association):
    m = js.simulate(jr.key(0), webmap).measurements
    cap = 8
    full = js.EKFSLAM.from_scenario(webmap, capacity=cap, association=association)
    grow = js.EKFSLAM.from_scenario(webmap, capacity=cap, association=association, blocks=(2, 4))
    a = js.run_filter(full, webmap.noise(), m, throw=False)
    b = js.run_filter(grow, webmap.noise(), m, throw=False)
    assert a.result == b.result == js.RESULTS.capacity_exceeded
    assert int(a.final_state.dropped) == int(b.final_state.dropped) > 0
    assert_same(a.info, b.info)


def test_evenly_spaced_blocks():
    make = lambda cap, blocks: js.EKFSLAM(js.Bicycle(), js.RangeBearing(), cap, blocks=blocks)  # noqa: E731
    assert make(500, 7).blocks == (63, 125, 188, 250, 313, 375, 438)
    assert make(70, 3).blocks == (18, 35, 53)
    assert make(70, 0).blocks == ()
    assert make(70, (35, 10, 70, 35)).blocks == (10, 35)
    assert make(63, "auto").blocks == ()
    assert make(150, "auto").blocks == (50, 100)
    assert make(1000, "auto").blocks == make(1000, 7).blocks


def test_bad_blocks_are_rejected(webmap, course):
    for bad in ("big", (2.5,), True):
        with pytest.raises(TypeError, match="blocks must be an int, a sequence of ints or 'auto'"):
            js.EKFSLAM.from_scenario(webmap, blocks=bad)
    with pytest.raises(ValueError, match="number of blocks must be >= 0"):
        js.EKFSLAM.from_scenario(webmap, blocks=-1)
    with pytest.raises(ValueError, match=r"blocks must lie in \[1, capacity=70\]"):
        js.EKFSLAM.from_scenario(webmap, blocks=(0, 10))
    grow = js.EKFSLAM.from_scenario(webmap, blocks=BLOCKS)
    with pytest.raises(ValueError, match="no reverse mode"):
        js.run_filter(grow, webmap.noise(), course, checkpoint_every=10)


def test_cli_blocks_option(tmp_path, capsys):
    from jaxslam.cli import main

    assert main(["montecarlo", "--filter", "fastslam2", "--blocks", "2", "--runs", "1"]) == 2
    assert "--blocks is only implemented for the EKFs" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: not a number of blocks nor sizes
        main(["montecarlo", "--blocks", "x", "--runs", "1"])


def test_replay_uses_blocks_only_where_they_repay_the_compile():
    from types import SimpleNamespace

    from jaxslam.jobs.replay import _repays_blocks

    assert _repays_blocks(SimpleNamespace(num_epochs=7230), 500)  # Victoria Park
    assert not _repays_blocks(SimpleNamespace(num_epochs=280), 150)  # its first minute
    assert not _repays_blocks(SimpleNamespace(num_epochs=1000), 400)  # a short log
