import pytest

from mems_ilc_ros import bench


def test_a_section_that_fails_in_its_own_process_says_its_error():
    """A bench section run in a process of its own (as the graph's are) that fails gives the process's
    own last error line, not the command line that ran it."""
    with pytest.raises(RuntimeError, match=r"^bench_no_such: exit 1: AttributeError: module 'mems_ilc_ros.bench' "
                                           r"has no attribute 'bench_no_such'$"):
        bench._in_own_process("bench_no_such")


def test_the_bench_prints_a_failed_sections_whole_error(capsys, monkeypatch):
    """The row of a failed section names it and holds its whole error text in the note column."""
    def broken():
        raise RuntimeError("x" * 200)
    monkeypatch.setattr(bench, "bench_arrays", broken)
    for name in ("bench_array_run", "bench_trial_length", "bench_trial_count", "bench_estimator"):
        monkeypatch.setattr(bench, name, lambda *a: [])
    assert bench.main(["--no-graph"]) == 1
    row = capsys.readouterr().out.splitlines()[1]
    assert row.startswith("broken failed ") and row.endswith("RuntimeError: " + "x" * 200)


def test_the_error_of_a_process_is_its_tracebacks_exception_line():
    """What a process writes after its traceback (a node's warning at exit) is not its error; a process
    without a traceback gives its last lines."""
    err = ("[INFO] [1.0] [camera_node]: start\nTraceback (most recent call last):\n  File \"x.py\", line 1, in f\n"
           "    g()\nAttributeError: no attribute 'g'\n[WARN] [1.0] [ilc_node]: context not shut down\n")
    assert bench._error_of(err) == "AttributeError: no attribute 'g'"
    assert bench._error_of("a\nb\nc\nd\n") == "b | c | d"
    assert bench._error_of("") == "no error text"
