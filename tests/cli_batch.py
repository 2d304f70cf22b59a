"""Run many `tnctl` command lines in one process (one import of torch and MuJoCo for all), for tests that need
a subprocess (an address-space limit): reads a JSON list of `{"argv": [...], "cwd": DIR}` on stdin and prints one
JSON line per command: `{"argv", "code", "err", "traceback", "seconds"}`.

`err` is everything written to stderr, at the file-descriptor level too (a C library's or a logging handler's
output is not missed). Any exception that escapes `tnctl.cli.main` is recorded as a traceback, not raised; a
command still running after `--timeout` seconds is stopped and recorded as "still running". `tnctl plant serve`
stops where it would start listening (its options are checked by then; no client will come), and `tnctl experiment`
where its runs would start (they are the other commands' runs, which the tests run themselves).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import sys
import tempfile
import time
import traceback

import tnctl
from tnctl.cli import main


class StillRunning(BaseException):
    """The command ran past the timeout."""


def _stop(*_: object) -> None:
    raise StillRunning()


def run(job: dict, timeout: int) -> dict:
    os.chdir(job["cwd"])
    start = time.perf_counter()
    code, tb = None, ""
    err = io.StringIO()
    with tempfile.TemporaryFile("w+") as fd_err:
        saved = os.dup(2)
        os.dup2(fd_err.fileno(), 2)
        signal.alarm(timeout)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(job["argv"])
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
        except StillRunning:
            tb = f"still running after {timeout} s"
        except BaseException:
            tb = traceback.format_exc()
        finally:
            signal.alarm(0)
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        fd_err.seek(0)
        raw = fd_err.read()
    return {"argv": job["argv"], "code": code, "err": err.getvalue() + raw, "traceback": tb, "seconds": time.perf_counter() - start}


if __name__ == "__main__":
    import tnctl.sim.plant_server
    from tnctl.experiments import paper

    timeout = int(sys.argv[sys.argv.index("--timeout") + 1]) if "--timeout" in sys.argv else 300
    tnctl.sim.plant_server.PlantServer.serve = lambda self, *args, **kwargs: []
    paper.run_demo = lambda *args, **kwargs: ({}, "")
    paper.run_paper = lambda *args, **kwargs: {}
    paper.claims = lambda metrics: []
    signal.signal(signal.SIGALRM, _stop)
    out = os.fdopen(os.dup(1), "w")
    for job in json.loads(sys.stdin.read()):
        print(json.dumps(run(job, timeout)), file=out, flush=True)
