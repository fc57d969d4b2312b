"""exit_process: the end of a mems-ilc process loses nothing that a normal exit keeps."""
import os
import subprocess
import sys

import pytest

EXE = os.path.join(os.path.dirname(sys.executable), "mems-ilc")

PROGRAM = """
import atexit, logging, sys, threading, time
from mems_ilc_ros.process_exit import exit_process
out = sys.argv[1]
atexit.register(lambda: open(out + ".atexit", "w").write("ran"))
log = logging.getLogger("t")
log.addHandler(logging.FileHandler(out + ".log"))
log.warning("logged")
if sys.argv[2] == "thread":  # a worker still writing when the main thread is done
    threading.Thread(target=lambda: (time.sleep(0.3), open(out + ".thread", "w").write("done"))).start()
for _ in range(20000):  # small writes: the last of them wait in the stream's buffer for a flush
    sys.stdout.write("x" * 10)
code = {"none": None, "text": "went wrong"}.get(sys.argv[3], sys.argv[3])
exit_process(int(code) if code and code.isdigit() else code)
"""


_BUFFERED = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout buffered, as by default


def _run(tmp_path, thread="no", code="3"):
    out = str(tmp_path / "f")
    p = subprocess.run([sys.executable, "-c", PROGRAM, out, thread, code], capture_output=True, text=True,
                       timeout=60, env=_BUFFERED)
    return p, out


def _read(path):
    with open(path) as fh:
        return fh.read()


def test_the_exit_code_output_atexit_functions_and_log_all_arrive(tmp_path):
    p, out = _run(tmp_path)
    assert p.returncode == 3
    assert p.stdout == "x" * 200000
    assert _read(out + ".atexit") == "ran"
    assert _read(out + ".log") == "logged\n"


@pytest.mark.parametrize("code, rc, err", [("none", 0, ""), ("text", 1, "went wrong\n"), ("0", 0, "")])
def test_codes_as_sys_exit_takes_them(tmp_path, code, rc, err):
    p, _out = _run(tmp_path, code=code)
    assert (p.returncode, p.stderr) == (rc, err)


def test_a_thread_still_running_is_waited_for(tmp_path):
    p, out = _run(tmp_path, thread="thread", code="5")
    assert p.returncode == 5
    assert _read(out + ".thread") == "done"
    assert len(p.stdout) == 200000


@pytest.mark.skipif(not os.path.exists(EXE), reason="the mems-ilc script is not installed (make setup)")
def test_the_mems_ilc_command_exits_through_it_with_mains_codes(tmp_path):
    key = tmp_path / "k"
    first = subprocess.run([EXE, "key", str(key)], capture_output=True, text=True, timeout=60)
    again = subprocess.run([EXE, "key", str(key)], capture_output=True, text=True, timeout=60)
    assert first.returncode == 0 and key.exists()
    assert again.returncode == 2 and again.stderr.startswith("mems-ilc: error:")
    with open(EXE) as fh:
        assert "entry()" in fh.read()  # the console script is cli.entry (setup.py), not cli.main


def test_what_c_code_wrote_to_stdout_arrives_and_a_closed_stdout_is_no_error(tmp_path):
    code = ("import ctypes; from mems_ilc_ros.process_exit import exit_process; "
            "ctypes.CDLL(None).printf(b'from C\\n'); exit_process(4)")
    with open(tmp_path / "out", "w") as out:  # a file: C's stdout is fully buffered, kept until a flush
        p = subprocess.run([sys.executable, "-c", code], stdout=out, timeout=60, env=_BUFFERED)
    assert p.returncode == 4 and _read(tmp_path / "out") == "from C\n"
    closed = subprocess.run([sys.executable, "-c", "import sys; from mems_ilc_ros.process_exit import exit_process; "
                             "assert sys.stdout is None; exit_process(4)"], preexec_fn=lambda: os.close(1),
                            capture_output=False, stderr=subprocess.PIPE, text=True, timeout=60)
    assert (closed.returncode, closed.stderr) == (4, "")
