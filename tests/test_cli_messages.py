"""The command line as a new user meets it (issue 21): exit codes, messages, nothing partial left behind.

Every case gives the exact command, its exit code and its message; runs are 0.05–0.2 s.
"""

import json
from pathlib import Path

import pytest

from spreader_mj.cli import main

TINY_RUN = ["--duration", "0.05", "--set", "feed.parcels_per_second=200"]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# ------------------------------------------------------------------ item 1

@pytest.mark.parametrize("argv", [["run", "--force", *TINY_RUN], ["sweep", *TINY_RUN], ["model", "--force"],
                                  ["accuracy", "--quick"]])
def test_out_that_is_a_file_is_refused_before_simulating(tmp_path, capsys, argv):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    code = main([*argv, "--out", str(afile)])
    assert code == 2
    assert f"--out {afile} is a file, not a directory" in capsys.readouterr().err
    assert _tree(tmp_path) == ["afile"] and afile.read_text() == "keep me"


@pytest.mark.parametrize("out", ["/proc/x", "/proc/x/y"])
def test_out_where_no_directory_can_be_made_is_refused(out, capsys):
    assert main(["run", "--out", out, *TINY_RUN]) == 2
    assert f"--out {out}: cannot create a directory in /proc" in capsys.readouterr().err


def test_out_under_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert main(["run", "--out", str(tmp_path / "afile" / "run"), *TINY_RUN]) == 2
    assert "is a file, so no directory can be made under it" in capsys.readouterr().err
    assert _tree(tmp_path) == ["afile"]


# ------------------------------------------------------------------ item 2

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ["sweep", "--tau", "70,80,90", "--rpm", "700", "--duration", "1.0", "--preset", "study",
         "--set", "feed.parcels_per_second=200", "--jobs", "1", "--no-plots"]
SWEEP_RUNS = ["tau70_rpm700_r0", "tau80_rpm700_r0", "tau90_rpm700_r0"]


def _traces(runs: Path) -> set[str]:
    """Runs with anything on disk: complete, staged or failed."""
    if not runs.is_dir():
        return set()
    return {n for n in SWEEP_RUNS for p in runs.iterdir()
            if p.name in (n, n + ".failed") or (p.name.startswith(f".{n}.") and p.name.endswith(".tmp"))}


def _rows(path: Path) -> dict[str, dict]:
    import csv
    with open(path, newline="") as f:
        return {r["run"]: r for r in csv.DictReader(f)}


def test_ctrl_c_on_a_sweep_starts_nothing_new_writes_the_csvs_and_exits_130(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from spreader_mj.study.rundir import is_complete

    out = tmp_path / "sweep"
    runs = out / "runs"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "spreader_mj", *SWEEP, "--out", str(out)], cwd=tmp_path,
                            env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        # Ctrl-C while the second run is in flight: the first is complete, the second is staged.
        while not (is_complete(runs / SWEEP_RUNS[0]) and _traces(runs) - {SWEEP_RUNS[0]}):
            assert proc.poll() is None, "the sweep ended before it could be interrupted"
            assert time.monotonic() < deadline
            time.sleep(0.01)
        started = _traces(runs)
        t_int = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        _, err = proc.communicate(timeout=60)
        waited = time.monotonic() - t_int
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "sweep interrupted: no new run started" in err and "spreader-mj sweep: interrupted" in err
    assert waited < 10, f"took {waited:.1f} s to stop"
    assert _traces(runs) <= started, "a run started after Ctrl-C"
    assert not any(p.name.endswith(".tmp") for p in runs.iterdir())  # no staging left behind
    rows = _rows(out / "summary.csv")
    assert sorted(rows) == SWEEP_RUNS
    for name, row in rows.items():  # every row says what is on disk
        if is_complete(runs / name):
            assert row["status"] == "ok" and row["exit_speed_mps.mean"], row
        elif (runs / f"{name}.failed").is_dir():
            error = json.loads((runs / f"{name}.failed" / "error.json").read_text())
            assert error["reason"] == "interrupted"
            assert row["status"] == "interrupted" and row["reason"] == "interrupted", row
        else:
            assert name not in started and row["status"] == "pending", row
    assert rows[SWEEP_RUNS[0]]["status"] == "ok" and rows[SWEEP_RUNS[-1]]["status"] == "pending"
    sweep_json = json.loads((out / "sweep.json").read_text())
    assert sweep_json["finished"] and sum(sweep_json["counts"].values()) == len(SWEEP_RUNS)
    assert json.loads((out / "failures.json").read_text()) == []  # an interrupt is no failure

    assert main([*SWEEP, "--out", str(out)]) == 0  # the same command finishes the grid
    assert sorted(p.name for p in runs.iterdir()) == SWEEP_RUNS
    assert all(r["status"] == "ok" for r in _rows(out / "summary.csv").values())


def test_run_interrupted_exits_130_not_the_guard_code(tmp_path, capsys, monkeypatch):
    import spreader_mj.cli.run as run_cli

    class Interrupt:
        def __init__(self, *a, **k):
            pass

        def __call__(self, t):
            raise KeyboardInterrupt

        def close(self):
            pass

    monkeypatch.setattr(run_cli, "Progress", Interrupt)
    out = tmp_path / "r"
    assert main(["run", "--out", str(out), *TINY_RUN]) == 130
    assert "spreader-mj run: interrupted: interrupted at t = " in capsys.readouterr().err
    assert not out.exists()
    assert json.loads((tmp_path / "r.failed" / "error.json").read_text())["reason"] == "interrupted"


# ------------------------------------------------------------------ item 3

@pytest.mark.parametrize("command", ["run", "sweep"])
@pytest.mark.parametrize("value, message", [
    ("90:65:5", "--tau (geometry.tau_deg) = '90:65:5': the range runs from start 90 up to stop 65, so stop must be >= start; "
                "for 65 … 90 write 65:90:5"),
    ("65:90:0", "--tau (geometry.tau_deg) = '65:90:0': the step of start:stop:step must be > 0, not 0"),
    ("abc", "--tau (geometry.tau_deg): 'abc' is not a number; expected a number, a list (a,b,c) or a range (start:stop:step)"),
    ("65,x", "--tau (geometry.tau_deg): 'x' in '65,x' is not a number"),
    ("nan", "--tau (geometry.tau_deg) = 'nan': values must be finite numbers"),
    ("65:90", "--tau (geometry.tau_deg) = '65:90': a range has three parts, start:stop:step"),
    # The range is the parameter's own, the same in every command: 0 and 180 are excluded.
    ("0", "--tau (geometry.tau_deg) = 0 is out of range; allowed: (0, 180)"),
    ("180", "--tau (geometry.tau_deg) = 180 is out of range; allowed: (0, 180)"),
])
def test_tau_messages_say_what_is_wrong(tmp_path, capsys, command, value, message):
    from spreader_mj.config.params import Geometry
    from spreader_mj.config.rules import allowed

    assert main([command, "--tau", value, "--out", str(tmp_path / "out"), *TINY_RUN]) == 2
    err = capsys.readouterr().err
    # Every message names the flag, the parameter it sets and that parameter's own range.
    assert message in err and "--tau (geometry.tau_deg)" in err and "[-inf, inf]" not in err
    assert err.rstrip().endswith(f"allowed: {allowed(Geometry, 'tau_deg')}") and allowed(Geometry, "tau_deg") == "(0, 180)"
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def blank_image(tmp_path_factory):
    import cv2
    import numpy as np
    path = tmp_path_factory.mktemp("img") / "blank.png"
    cv2.imwrite(str(path), np.zeros((480, 640, 3), np.uint8))
    return path


@pytest.mark.parametrize("argv, message", [
    (["--roi", "0,0,700,400"], "roi (0.0, 0.0, 700.0, 400.0) reaches beyond the 640x480 image: it must lie "
                               "within 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480"),
    (["--roi", "700,0,800,400"], "roi (700.0, 0.0, 800.0, 400.0) lies outside the 640x480 image"),
    # A negative list after the option, with or without '=': the same message, not an argparse error.
    (["--roi", "-5,0,600,400"], "roi (-5.0, 0.0, 600.0, 400.0) reaches beyond the 640x480 image"),
    (["--roi=-5,0,600,400"], "roi (-5.0, 0.0, 600.0, 400.0) reaches beyond the 640x480 image"),
])
def test_roi_messages(blank_image, capsys, argv, message):
    before = sorted(blank_image.parent.iterdir())
    assert main(["angle", str(blank_image), *argv]) == 2
    assert message in capsys.readouterr().err
    assert sorted(blank_image.parent.iterdir()) == before  # no _angles.png of a refused region


def test_negative_value_after_an_option_is_its_value():
    from spreader_mj.cli import _join_negative_values, build_parser
    parser = build_parser()
    assert parser.parse_args(_join_negative_values(parser, ["angle", "i.png", "--apex", "-3,4"])).apex == (-3.0, 4.0)
    # A flag that takes no value is left alone.
    assert _join_negative_values(parser, ["angle", "--json", "-3"]) == ["angle", "--json", "-3"]


# ------------------------------------------------------------------ item 4

@pytest.mark.parametrize("command", ["run", "sweep"])
def test_full_scene_ending_before_the_baffle_opens_is_refused(tmp_path, capsys, command):
    assert main([command, "--scene", "full", "--duration", "0.5", "--out", str(tmp_path / "full")]) == 2
    assert ("run.duration_s = 0.5 s ends before the hopper's baffle opens at hopper.baffle_open_time_s = 2 s, "
            "so scene 'full' would feed nothing to the discs; allowed: run.duration_s > 2 s"
            in capsys.readouterr().err)
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def empty_full_run(tmp_path_factory):
    """A full run that opens its baffle (0.1 s) but ends (0.15 s) before any parcel reaches the discs."""
    import contextlib
    import io
    out = tmp_path_factory.mktemp("full") / "empty"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["run", "--scene", "full", "--duration", "0.15", "--set", "hopper.baffle_open_time_s=0.1",
                     "--set", "hopper.fill_time_s=0.1", "--out", str(out)])
    return out, code, err.getvalue()


def test_a_run_with_no_parcel_says_why(empty_full_run, capsys):
    out, code, err = empty_full_run
    assert code == 0 and json.loads((out / "summary.json").read_text())["particles_simulated"] == 0
    assert ("warning: no parcel was fed in 0.15 s (scene full: the hopper's baffle opens at "
            "hopper.baffle_open_time_s" in err)


def test_feed_on_a_run_that_fed_nothing_names_the_cause(empty_full_run, tmp_path, capsys):
    out, _, _ = empty_full_run
    assert main(["feed", str(out), "--out", str(tmp_path / "feed.toml")]) == 2
    err = capsys.readouterr().err
    assert (f"{out}: no parcel reached the discs in this run, so it measured no feed: it ended at t = 0.15 s, "
            "and the hopper's baffle opens at hopper.baffle_open_time_s = 0.1 s" in err)
    assert "with this version" not in err and not list(tmp_path.iterdir())


def test_console_says_why_a_short_run_has_no_fan_and_no_parcel(tmp_path, capsys):
    assert main(["run", "--duration", "0.2", "--render", "--out", str(tmp_path / "r"), *TINY_RUN[2:]]) == 0
    err = capsys.readouterr().err
    assert "no fan angles: the steady window 0.2–-0.05 s is empty" in err and "run longer" in err
    assert "fan (image) not measured: no parcel fed in the steady window 0.2--0.05 s was seen" in err
    assert main(["run", "--duration", "0.002", "--out", str(tmp_path / "none")]) == 0
    assert "warning: no parcel was fed in 0.002 s, so every figure is n/a" in capsys.readouterr().err


def test_single_disc_console_says_the_two_disc_values_are_mirrored(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path / "r"), *TINY_RUN]) == 0
    assert "two discs (one disc mirrored in x = 0): overall" in capsys.readouterr().out


# ------------------------------------------------------------------ item 5

def test_failed_directory_holds_what_readme_says_and_a_rerun_says_it_replaces_it(tmp_path, capsys):
    out = tmp_path / "tight"
    guard = ["--set", "solver.max_penetration_ratio=0.02"]
    assert main(["run", "--duration", "0.2", "--out", str(out), *guard]) == 3
    failed = tmp_path / "tight.failed"
    assert sorted(p.name for p in failed.iterdir()) == ["config.toml", "error.json", "events.npz", "landings.npz",
                                                        "model.xml"]
    capsys.readouterr()
    assert main(["run", "--out", str(out), *TINY_RUN]) == 0
    assert f"note: {failed}/ of an earlier attempt is replaced by this run" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tight"]
    # With a recording the note says that it goes too.
    assert main(["run", "--duration", "0.2", "--out", str(out), "--force", "--rerun", *guard]) == 3
    assert (failed / "recording.rrd").is_file()
    capsys.readouterr()
    assert main(["run", "--out", str(out), "--force", *TINY_RUN]) == 0
    assert f"note: {failed}/ of an earlier attempt (its recording included) is replaced by this run" \
        in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tight"]


def test_model_names_its_settings_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "m"
    argv = ["model", "--scene", "full", "--set", "geometry.housing=true", "--out", str(out)]
    assert main(argv) == 0
    path = out / "spreader_full_tau80_housingtrue.xml"
    assert sorted(p.name for p in out.iterdir()) == [path.name]
    stamp = path.stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 2
    assert f"--out {out} already holds {path}; pass --force to replace" in capsys.readouterr().err
    assert path.stat().st_mtime_ns == stamp
    assert main([*argv, "--force"]) == 0 and sorted(p.name for p in out.iterdir()) == [path.name]


def test_model_help_gives_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["model", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for default in ("(default: geometry.tau_deg, 80)", "(default: dual)", "(default: operation.speed_rpm, 700)",
                    "(default: models)"):
        assert default in text


def test_sweep_json_says_what_was_simulated_and_names_runs_of_an_earlier_grid(tmp_path, capsys):
    out = tmp_path / "s"
    small = ["sweep", "--rpm", "700", "--duration", "0.05", "--set", "feed.parcels_per_second=200",
             "--jobs", "1", "--no-plots", "--out", str(out)]
    assert main([*small, "--scene", "single", "--tau", "70"]) == 0
    note = json.loads((out / "sweep.json").read_text())["preset_note"]
    assert "one disc, mirrored in x = 0" in note and "both discs" not in note and "drag on" in note
    assert note.endswith("fed from a landing set")
    capsys.readouterr()
    assert main([*small, "--scene", "single", "--tau", "80"]) == 0
    err = capsys.readouterr().err
    assert "sweep: 1 complete run(s) in" in err and "are not in this grid and not in summary.csv" in err
    assert json.loads((out / "sweep.json").read_text())["runs_outside_grid"] == ["tau70_rpm700_r0"]
    assert (out / "runs" / "tau70_rpm700_r0" / "summary.json").is_file()  # kept


def test_unreachable_dask_scheduler_fails_fast_and_writes_nothing(tmp_path, capsys):
    import time
    pytest.importorskip("distributed")
    t0 = time.monotonic()
    code = main(["sweep", "--executor", "dask", "--scheduler", "tcp://127.0.0.1:9", "--duration", "0.05",
                 "--out", str(tmp_path / "s")])
    assert code == 2 and time.monotonic() - t0 < 10
    assert "--scheduler tcp://127.0.0.1:9: cannot connect to a Dask scheduler" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ item 6

def test_version(capsys):
    from spreader_mj import __version__
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out == f"spreader-mj {__version__}\n"


def test_python_m_spreader_mj_is_the_command():
    import os
    import subprocess
    import sys

    from spreader_mj import __version__
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", "spreader_mj", "--version"], capture_output=True, text=True, env=env)
    assert (done.returncode, done.stdout) == (0, f"spreader-mj {__version__}\n")
    done = subprocess.run([sys.executable, "-m", "spreader_mj", "run", "--tau", "0", "--out", "x"],
                          capture_output=True, text=True, env=env)
    assert done.returncode == 2 and "--tau (geometry.tau_deg) = 0 is out of range" in done.stderr


@pytest.mark.parametrize("argv", [["params"], ["reference", "--tau", "80", "--json"]])
def test_output_into_a_closed_pipe_stops_quietly(argv):
    """``spreader-mj params | head -0``: the reader is gone; exit 141 (128 + SIGPIPE), no traceback."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "spreader_mj", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    proc.stdout.close()  # before the command writes: a small output, too, meets a closed pipe
    err = proc.stderr.read()
    assert (proc.wait(timeout=60), err) == (141, "")


def test_reference_takes_set_like_every_command(capsys):
    def speed(argv):
        assert main(["reference", "--json", *argv]) == 0
        return json.loads(capsys.readouterr().out)[0]["v_abs_speed_mps"]
    # More blade friction holds the particle back: --set reaches the solver as --friction does.
    assert speed(["--set", "contact.steel_friction=0.3"]) == speed(["--friction", "0.3"]) < speed([])
    assert main(["reference", "--set", "contact.steel_friction=-1"]) == 2
    assert "contact.steel_friction" in capsys.readouterr().err


class _Terminal:
    """A stderr stand-in that says it is a terminal and keeps what is written."""

    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass

    def isatty(self):
        return True


def test_progress_bars_are_tqdm_on_a_terminal_and_silent_elsewhere():
    import io

    from spreader_mj.cli.run import Progress
    from spreader_mj.study.sweep import SweepProgress
    term = _Terminal()
    p = Progress(0.3, stream=term)
    for t in (0.1, 0.2, 0.3):
        p(t)
    assert "100%" in term.text and "t = 0.30/0.30 s" in term.text
    log = io.StringIO()
    p = Progress(0.3, stream=log)
    p(0.3)
    assert log.getvalue() == ""
    s = SweepProgress(3, 1, stream=log)
    s.begin(2, "1 local worker process(es)")
    s({"name": "a", "status": "ok", "reason": "", "wall_time_s": 1.0})
    # After Ctrl-C: the runs stopped and the ones never started are not counted as done.
    s({"name": "b", "status": "interrupted", "reason": "interrupted", "wall_time_s": 0.2})
    s({"name": "c", "status": "pending", "reason": ""})
    s.close()
    lines = log.getvalue().splitlines()
    assert lines[1].startswith("[2/3 done, 0 failed] a ok in 1.0 s")
    assert lines[2:] == ["[2/3 done, 0 failed] b interrupted", "[2/3 done, 0 failed] c not started"]


def test_run_directory_modes_follow_the_umask(tmp_path):
    import os
    import stat
    old = os.umask(0o022)
    try:
        assert main(["run", "--out", str(tmp_path / "r"), *TINY_RUN]) == 0
        assert main(["run", "--out", str(tmp_path / "g"), *TINY_RUN, "--set", "solver.max_penetration_ratio=0.02",
                     "--duration", "0.1", "--set", "feed.landings_file="]) == 3
    finally:
        os.umask(old)
    for directory in (tmp_path / "r", tmp_path / "g.failed"):
        assert stat.S_IMODE(directory.stat().st_mode) == 0o755, directory
        for f in directory.iterdir():
            assert stat.S_IMODE(f.stat().st_mode) == 0o644, f


# ------------------------------------------------------------------ item 7

def _hidden_worker(scheduler: str, *, hide: Path, cwd: Path, env: dict):
    """A Dask worker process in its own mount namespace, where an empty tmpfs covers ``hide``
    (the client's disk as a cloud worker sees it: the path, if at all, on another disk), run
    from ``cwd``; None when this machine allows no mount namespace."""
    import shutil
    import subprocess
    import sys
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    script = (f'mount -t tmpfs tmpfs "{hide}" && cd "{cwd}" && exec "{sys.executable}" -m '
              f'distributed.cli.dask_worker {scheduler} --nworkers 1 --nthreads 1 --no-nanny --no-dashboard')
    for flags in (["-m"], ["-r", "-m"]):  # as root, else in a user namespace
        probe = subprocess.run([unshare, *flags, "--propagation", "private", "sh", "-c",
                                f'mount -t tmpfs tmpfs "{hide}"'], capture_output=True)
        if probe.returncode == 0:
            return subprocess.Popen([unshare, *flags, "--propagation", "private", "sh", "-c", script],
                                    env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    start_new_session=True)
    return None


def test_dask_worker_without_the_clients_disk_returns_each_run_packed(tmp_path):
    import os
    import signal

    distributed = pytest.importorskip("distributed")
    from spreader_mj.study.rundir import is_complete

    client_disk, worker_cwd = tmp_path / "client", tmp_path / "worker"
    client_disk.mkdir()
    worker_cwd.mkdir()
    (client_disk / "only_on_the_client").write_text("")
    out = client_disk / "sweep"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        worker = _hidden_worker(cluster.scheduler_address, hide=client_disk, cwd=worker_cwd, env=env)
        if worker is None:
            pytest.skip("no mount namespace here (unshare -m / -rm) to hide the client's disk from a worker")
        try:
            client.wait_for_workers(1, timeout=60)
            # The worker runs elsewhere and does not see the client's --out.
            assert client.submit(os.getcwd, pure=False).result() == str(worker_cwd)
            assert client.submit(os.listdir, str(client_disk), pure=False).result() == []
            code = main(["sweep", "--preset", "study", "--tau", "80", "--duration", "0.2",
                         "--set", "feed.parcels_per_second=200",
                         # a steady window that fits 0.2 s, so the good run has stream metrics
                         "--set", "measure.steady_start_s=0.02", "--set", "measure.steady_end_margin_s=0.05",
                         "--vary", "solver.max_penetration_ratio=0.001,0.9", "--no-plots",
                         "--executor", "dask", "--scheduler", cluster.scheduler_address, "--out", str(out)])
        finally:
            os.killpg(worker.pid, signal.SIGTERM)
            worker.wait(timeout=30)
    assert code == 1  # the 0.001 run fails by design
    bad, good = "tau80_rpm700_max_penetration_ratio0.001_r0", "tau80_rpm700_max_penetration_ratio0.9_r0"
    runs = out / "runs"
    assert sorted(p.name for p in runs.iterdir()) == [f"{bad}.failed", good]  # no marker, no staging left
    assert is_complete(runs / good)
    assert sorted(p.name for p in (runs / good).iterdir()) == ["config.toml", "events.npz", "model.xml",
                                                               "summary.json"]
    assert json.loads((runs / f"{bad}.failed" / "error.json").read_text())["guard"] == "penetration"
    rows = _rows(out / "summary.csv")
    assert rows[good]["status"] == "ok" and rows[good]["exit_speed_mps.mean"]
    assert rows[bad]["status"] == "failed" and rows[bad]["reason"] == "guard:penetration"
    failures = json.loads((out / "failures.json").read_text())
    assert failures[0]["failed_dir"] == str((runs / f"{bad}.failed").resolve())  # the client's path
    # the same numbers as the run made in place
    assert main(["run", "--config", str(runs / good / "config.toml"), "--out", str(tmp_path / "here")]) == 0
    assert (tmp_path / "here" / "events.npz").read_bytes() == (runs / good / "events.npz").read_bytes()


def test_a_damaged_transfer_is_refused(tmp_path):
    from spreader_mj.study.transfer import pack_run, unpack_run
    run = tmp_path / "made" / "tau80_rpm700_r0"
    run.mkdir(parents=True)
    (run / "summary.json").write_text("{}")
    packed = pack_run(run)
    runs = tmp_path / "runs"
    runs.mkdir()
    with pytest.raises(ValueError, match="SHA-256 does not match"):
        unpack_run({**packed, "data": packed["data"][:-1] + b"x"}, runs)
    with pytest.raises(ValueError, match="is not a run directory's name"):
        unpack_run({**packed, "name": "../evil"}, runs)
    assert not list(runs.iterdir())
    assert (unpack_run(packed, runs) / "summary.json").read_text() == "{}"


# ------------------------------------------------------------------ README

def test_readme_documents_every_command_and_option():
    """Each sub-command has a README section ``### `spreader-mj NAME` `` that names each of its options."""
    import argparse
    import re

    from spreader_mj.cli import build_parser

    readme = (ROOT / "README.md").read_text()
    sections = dict(re.findall(r"### `spreader-mj (\w+)`\n(.*?)(?=\n### |\n## |\Z)", readme, re.S))
    parser = build_parser()
    assert all(o in readme for a in parser._actions for o in a.option_strings if o.startswith("--"))  # --version
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    missing = [f"{name} (no section)" for name in commands.choices if name not in sections]
    missing += [f"{name} {option}" for name, sub in commands.choices.items() if name in sections
                for action in sub._actions for option in action.option_strings
                if option.startswith("--") and option != "--help"
                and not re.search(re.escape(option) + r"(?![\w-])", sections[name])]
    assert not missing, f"not in README.md: {', '.join(missing)}"
