import pytest

from mems_ilc_ros import bench


def test_a_section_that_fails_in_its_own_process_says_its_error():
    """A bench section run in a process of its own (as the graph's are) that fails gives the process's
    own last error line, not the command line that ran it."""
    with pytest.raises(RuntimeError, match=r"^bench_no_such: exit 1: AttributeError: module 'mems_ilc_ros.bench' "
                                           r"has no attribute 'bench_no_such'$"):
        bench._in_own_process("bench_no_such")


def test_the_bench_prints_a_failed_sections_whole_error(capsys, monkeypatch):
    """The row of a failed section holds its whole error text (the name column and then the note's)."""
    def broken():
        raise RuntimeError("x" * 200)
    monkeypatch.setattr(bench, "bench_arrays", broken)
    for name in ("bench_array_run", "bench_trial_length", "bench_estimator"):
        monkeypatch.setattr(bench, name, lambda *a: [])
    assert bench.main(["--no-graph"]) == 1
    out = capsys.readouterr().out
    row = out.splitlines()[1]
    assert row.startswith("broken failed: RuntimeError: x") and row.count("x") == 200  # cut at the name's width before
