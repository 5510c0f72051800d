"""The association strategies (`jaxslam.filters._association`): each one's decisions on a scan
worked out by hand, the slots new landmarks take, and the filters' construction from a name or
an object. The strategies inside whole runs: `test_ekf.py`, `test_jcbb.py`, `test_fastslam.py`."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxslam as js
from jaxslam.filters import (
    DISCARDED,
    DROPPED,
    INVALID,
    JCBB,
    NEW,
    Known,
    NearestNeighbour,
)

SENSOR = js.RangeBearing()
# Four slots, the first two mapped; five observation slots, the last empty.
ACTIVE = jnp.array([True, True, False, False])
VALID = jnp.array([True, True, True, True, False])
IDS = jnp.array([1, 2, 0, 7, 3], jnp.int32)
Z = jnp.zeros((5, 2))


def test_known_takes_the_id_as_the_slot():
    assoc = Known().associate(SENSOR, Z, VALID, IDS, ACTIVE, None, None)
    # id 1: mapped; id 2: not yet (new); id 0: mapped; id 7: beyond 4 slots; empty slot.
    np.testing.assert_array_equal(assoc, [1, NEW, 0, DROPPED, INVALID])
    new = assoc == NEW
    np.testing.assert_array_equal(Known().new_slots(ACTIVE, new, IDS)[new], [2])
    np.testing.assert_array_equal(Known().new_slots(ACTIVE, new, IDS)[3], 4)  # none: >= N
    # Leading blocks: the largest observed id + 1, at least the last active slot.
    assert int(Known().slots_needed(2, VALID, IDS, 4)) == 4  # id 7 is beyond: all of them
    assert int(Known().slots_needed(2, VALID.at[3].set(False), IDS, 4)) == 3


def test_nearest_neighbour_gates():
    # NIS of each observation against each slot (columns 2, 3 are empty slots).
    nis = jnp.array(
        [
            [1.0, 2.5, 0.0, 0.0],  # both compatible: the smaller normalised distance (nd)
            [9.0, 8.0, 0.0, 0.0],  # neither compatible, but not far enough: discarded
            [30.0, 40.0, 0.0, 0.0],  # far from both: new
            [3.5, 50.0, 0.0, 0.0],  # compatible with slot 0 only
            [0.1, 0.1, 0.0, 0.0],  # empty observation slot
        ]
    )
    nd = nis + jnp.array([2.0, 0.0, 0.0, 0.0])  # slot 0's larger det makes slot 1 nearer
    nn = NearestNeighbour(gate_accept=4.0, gate_new=25.0)
    assoc = nn.associate(SENSOR, Z, VALID, IDS, ACTIVE, nis, nd)
    np.testing.assert_array_equal(assoc, [1, DISCARDED, NEW, 0, INVALID])
    # A wider acceptance gate makes the second compatible with slot 1.
    wide = NearestNeighbour(gate_accept=8.5, gate_new=25.0)
    assert int(wide.associate(SENSOR, Z, VALID, IDS, ACTIVE, nis, nd)[1]) == 1
    # New landmarks take the next free slots in observation order.
    new = jnp.array([False, True, False, True, False])
    np.testing.assert_array_equal(nn.new_slots(ACTIVE, new, IDS)[new], [2, 3])
    assert int(nn.slots_needed(2, VALID, IDS, 4)) == 4
    assert int(nn.slots_needed(1, VALID, IDS, 9)) == 5


def test_strategies_declare_what_they_read():
    assert not Known.needs_compatibility and not Known.needs_joint
    assert NearestNeighbour.needs_compatibility and not NearestNeighbour.needs_joint
    assert JCBB.needs_joint
    assert js.filters.ASSOCIATIONS == {"known": Known, "nn": NearestNeighbour, "jcbb": JCBB}


@pytest.mark.parametrize("cls", [js.EKFSLAM, js.FastSLAM])
def test_a_name_and_its_object_make_the_same_filter(cls):
    args = (js.Bicycle(), SENSOR, 6)
    by_name = cls(*args, association="nn", gate_accept=3.0, gate_new=20.0)
    assert by_name == cls(*args, association=NearestNeighbour(gate_accept=3.0, gate_new=20.0))
    assert by_name.association == NearestNeighbour(3.0, 20.0)
    assert cls(*args).association == NearestNeighbour()  # the reference gates, 4 and 25
    assert cls(*args, association="known").association == Known()


def test_refusals():
    args = (js.Bicycle(), SENSOR, 6)
    with pytest.raises(ValueError, match="gate_accept <= gate_new"):
        js.EKFSLAM(*args, gate_accept=30.0, gate_new=25.0)
    with pytest.raises(ValueError, match="gate_accept <= gate_new"):
        NearestNeighbour(gate_accept=-1.0)
    with pytest.raises(ValueError, match="gates of an association object are its own"):
        js.EKFSLAM(*args, association=JCBB(), gate_new=30.0)
    with pytest.raises(ValueError, match="association must be one of"):
        js.EKFSLAM(*args, association="nearest")
    with pytest.raises(ValueError, match="association must be one of"):
        js.FastSLAM(*args, association="jcbb")
    with pytest.raises(ValueError, match="joint covariance"):
        js.FastSLAM(*args, association=JCBB())
