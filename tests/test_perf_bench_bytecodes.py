"""``sil_bytecodes_per_cycle`` (rideblend bench, section sil) is a count, not a time: the same loop gives the
same number whatever the machine's load -- the reason it is in the bench beside ``sil_speedup``.
The bounds are only a sanity check (the loop ran ~2800 bytecodes per cycle when this was written, ~3500
before the speed-ups of issue 10): a tracer that counted nothing, or everything twice, falls outside."""
from rideblend.bench.loops import sil_bytecodes_per_cycle


def test_sil_bytecodes_per_cycle_is_a_count_of_the_loop_alone():
    first = sil_bytecodes_per_cycle(0.1)
    assert sil_bytecodes_per_cycle(0.1) == first  # deterministic: the load does not enter
    assert 1000.0 < first < 10000.0


def test_lockstep_bytecodes_per_cycle_is_nearly_a_count():
    """``lockstep_bytecodes_per_cycle`` (section hil): the plant's and the controller's work per lockstep
    cycle over the embedded bus. Nearly a count: the waits for the broker's thread are not counted (CI
    beside two CPU-bound processes: counted, they moved it by 1.02 %), what is left moves by 0.1 % here,
    quiet or beside two such processes; 1 % between two runs. The bounds are a sanity check (~12 200
    when this was written, ~13 000 before the codec's plans); a bad argument is an error naming it
    (review: 0 cycles divided by zero)."""
    import pytest

    from rideblend.bench.loops import lockstep_bytecodes_per_cycle

    first, second = lockstep_bytecodes_per_cycle(60), lockstep_bytecodes_per_cycle(60)
    assert abs(first - second) <= 0.01 * first
    assert 5000.0 < first < 30000.0
    for bad in ({"cycles": 0}, {"cycles": -1}, {"warmup": -1}):
        with pytest.raises(ValueError, match="cycles must be an integer"):
            lockstep_bytecodes_per_cycle(**bad)


def test_lockstep_python_bytecodes_are_what_the_build_leaves_in_python():
    """``lockstep_python_bytecodes_per_cycle``: the same cycles counted as they run here. Compiled, the loop's
    modules execute none, so it is well below the pure count (~1 300 against ~12 000 when this was written;
    the bound is loose); in a pure build the two counts are the same loop, to the 1 % the waits allow."""
    from rideblend.bench.loops import _loop_compiled, lockstep_bytecodes_per_cycle

    pure, here = lockstep_bytecodes_per_cycle(60), lockstep_bytecodes_per_cycle(60, as_built=True)
    if _loop_compiled():
        assert 0.0 < here < 0.5 * pure
    else:
        assert abs(here - pure) <= 0.01 * pure
