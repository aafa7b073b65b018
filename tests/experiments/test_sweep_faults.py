"""Reliability faults of the sweep runner: a directory lock, arguments checked in the parent,
one-line errors for corrupt records, workers that die with the sweep, whole appends."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lfd_torch.experiments import Sweep, run_sweep
from lfd_torch.experiments.__main__ import main
from lfd_torch.experiments.runner import LOCK_FILE, SweepLocked

ROOT = Path(__file__).resolve().parents[2]

# one figure, one cheap learner, two units (data sets) of one H_E: a sweep of about a second
ARGS = [
    "--figure",
    "7",
    "--algorithms",
    "Classif",
    "--h-grid",
    "5",
    "--n-garnets",
    "1",
    "--n-datasets",
    "2",
    "--steps",
    "5",
    "--workers",
    "1",
    "--no-progress",
    "--no-report",
]


def _cli(argv: list[str]) -> int:
    """``main(argv)``'s exit code, argparse's own ``SystemExit`` included."""
    try:
        return main(argv)
    except SystemExit as err:
        return int(err.code or 0)


def _one_line(err: str) -> str:
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("error: "), err
    return lines[0]


def _files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def done(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished sweep of ``ARGS``: copy it, do not change it."""
    out = tmp_path_factory.mktemp("done") / "out"
    assert main([*ARGS, "--out", str(out)]) == 0
    assert len((out / "results.jsonl").read_text().splitlines()) == 2
    return out


@pytest.fixture
def copy(done: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(done, out)
    return out


# ------------------------------------------------------------------------------------- 1. lock


HOLDER = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
os.ftruncate(fd, 0)
os.write(fd, f"{os.getpid()}\\n".encode())
print("locked", flush=True)
time.sleep(120)
"""


def _hold_lock(out: Path) -> subprocess.Popen:
    """Another process that holds ``out``'s lock, as a running sweep does."""
    out.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out / LOCK_FILE)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def test_a_second_sweep_into_a_locked_out_is_refused_and_writes_nothing(
    copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"  # a sweep just started: only its lock is there
    holders = [_hold_lock(copy), _hold_lock(empty)]
    try:
        before = _files(copy)
        for out, holder in zip((copy, empty), holders, strict=True):
            capsys.readouterr()
            assert _cli([*ARGS, "--out", str(out)]) == 2
            line = _one_line(capsys.readouterr().err)
            assert f"pid {holder.pid}" in line and "in use by another sweep" in line
        assert _files(copy) == before  # records, sweep.json and the lock untouched
        assert sorted(p.name for p in empty.iterdir()) == [LOCK_FILE]
        with pytest.raises(SweepLocked) as info:  # the Python API too
            run_sweep(Sweep(figures=(7,), algorithms=("Classif",), h_grid=(5,)), empty)
        assert info.value.pid == holders[1].pid
        assert sorted(p.name for p in empty.iterdir()) == [LOCK_FILE]
        # --report-only takes no lock: it reads the records of a running sweep
        assert _cli(["--report-only", "--preset", "quick", "--out", str(copy)]) == 0
    finally:
        for holder in holders:
            _stop(holder)
    # the holder is gone, and so is its lock (flock goes with the process): the sweep runs,
    # holds the lock with its own pid while it does, and leaves the lock file empty
    seen: list[str] = []
    sweep = Sweep(figures=(7,), algorithms=("Classif",), h_grid=(5,), n_garnets=1, n_datasets=1)
    sweep = Sweep(**{**sweep.to_json(), "steps": 5})
    run_sweep(
        sweep,
        empty,
        workers=1,
        progress=False,
        on_unit=lambda u: seen.append((empty / LOCK_FILE).read_text()),
    )
    assert seen == [f"{os.getpid()}\n"]
    assert (empty / LOCK_FILE).read_text() == ""
    assert len((empty / "results.jsonl").read_text().splitlines()) == 1


# ------------------------------------------------------------------------------- 2. arguments


BAD_ARGUMENTS = [
    (["--gamma", "1.5"], "--gamma"),
    (["--gamma", "1"], "--gamma"),
    (["--gamma", "-0.1"], "--gamma"),
    (["--gamma", "nan"], "--gamma"),
    (["--gamma", "inf"], "--gamma"),
    (["--steps", "-1"], "--steps"),
    (["--steps", "0"], "--steps"),
    (["--steps", "abc"], "--steps"),
    (["--boost-steps", "-5"], "--boost-steps"),
    (["--solver-iterations", "0"], "--solver-iterations"),
    (["--boost-depth", "1000"], "--boost-depth"),
    (["--workers", "-1"], "--workers"),
    (["--workers", "0"], "--workers"),
    (["--n-garnets", "0"], "--n-garnets"),
    (["--n-datasets", "-3"], "--n-datasets"),
    (["--seed", "-1"], "--seed"),
    (["--l-ne", "1e9"], "--l-ne"),  # not an integer
    (["--l-ne", "1000000000"], "--l-ne"),  # over the budget
    (["--l-ne", "100000", "--h-ne", "1000"], "L_NE x H_NE"),  # 1e8 transitions a data set
    (["--l-e", "100000", "--h-grid", "5,200"], "L_E x max(H_E)"),
    (["--n-garnets", "100000", "--n-datasets", "1000"], "units"),
    (["--h-grid", "5,x"], "--h-grid"),
    (["--h-grid", "5,,10"], "empty item"),  # not the sweep over 5 and 10
    (["--h-grid", ""], "--h-grid is empty"),  # not the preset's grid
    (["--figure", ""], "--figure is empty"),
    (["--h-grid", "1"], "H_E"),
    (["--h-grid", "5,5"], "--h-grid"),
    (["--figure", "11"], "figures"),
    (["--figure", "7,7"], "--figure"),
    (["--algorithms", "Nope"], "Nope"),
    (["--address", "auto"], "--address"),
]


@pytest.mark.parametrize(
    ("bad", "named"), BAD_ARGUMENTS, ids=[" ".join(bad) for bad, _ in BAD_ARGUMENTS]
)
def test_a_bad_argument_is_one_line_exit_2_and_writes_nothing(
    bad: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert _cli([*ARGS, *bad, "--out", str(out)]) == 2
    assert named in _one_line(capsys.readouterr().err)
    assert not out.exists()


def test_an_out_that_is_a_file_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for out in (afile, afile / "sub"):
        assert _cli([*ARGS, "--out", str(out)]) == 2
        assert f"{afile} is a file, not a directory" in _one_line(capsys.readouterr().err)
    assert afile.read_text() == "keep me"


def test_a_bad_argument_fails_in_the_parent_with_no_traceback(tmp_path: Path) -> None:
    """The real command: no worker starts, no traceback, no directory; the Python API too."""
    out = tmp_path / "out"
    for bad in (["--gamma", "nan"], ["--workers", "-1"], ["--l-ne", "1e9"]):
        done = subprocess.run(
            [sys.executable, "-m", "lfd_torch.experiments", *ARGS, *bad, "--out", str(out)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 2, done.stderr
        assert bad[0] in _one_line(done.stderr)
        assert done.stdout == ""
        assert not out.exists()
    with pytest.raises(ValueError, match="gamma"):
        run_sweep(Sweep(gamma=1.5), out, workers=1, progress=False)
    with pytest.raises(ValueError, match="workers"):
        run_sweep(Sweep(), out, workers=-1, progress=False)
    assert not out.exists()


# --------------------------------------------------------------------------- 3. corrupt records


@pytest.mark.parametrize(
    ("line", "why"), [("{not json", "corrupt record"), ("[1, 2]", "JSON object")]
)
def test_a_corrupt_record_is_one_line_exit_2_for_a_run_and_a_report(
    copy: Path, line: str, why: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = copy / "results.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([line, *lines[1:]]) + "\n")  # line 1 of 2, not a cut-short last
    before = _files(copy)
    capsys.readouterr()
    assert _cli([*ARGS, "--out", str(copy)]) == 2  # a run that would resume
    run = _one_line(capsys.readouterr().err)
    assert "results.jsonl:1: " in run and why in run
    assert _files(copy) == before  # nothing rewritten, not even sweep.json
    assert _cli(["--report-only", "--preset", "quick", "--out", str(copy)]) == 2
    report = _one_line(capsys.readouterr().err)
    assert "results.jsonl:1: " in report
    assert _files(copy) == before


def test_a_corrupt_sweep_file_is_one_line_exit_2(
    copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (copy / "sweep.json").write_text('{"hash": ')
    before = _files(copy)
    assert _cli([*ARGS, "--out", str(copy)]) == 2
    assert "sweep.json: not a sweep file" in _one_line(capsys.readouterr().err)
    assert _files(copy) == before


# ----------------------------------------------------------------------------- 4. worker death


def _processes() -> dict[int, tuple[int, str, str]]:
    """pid -> (parent pid, state, start time) of every process, from /proc/*/stat."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
        out[int(entry.name)] = (int(fields[1]), fields[0], fields[19])
    return out


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid: int, start: str) -> bool:
    """Running (not a zombie nobody reaps, not a new process with the same pid)."""
    now = _processes().get(pid)
    return now is not None and now[2] == start and now[1] not in ("Z", "X")


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


@needs_proc
@pytest.mark.slow
def test_pool_workers_die_when_the_sweep_is_killed(tmp_path: Path) -> None:
    """SIGKILL the sweep process (not its group) once its two workers run units: the workers
    must not outlive it (without PR_SET_PDEATHSIG they wait on the task queue forever)."""
    sweep = Sweep(figures=(7,), algorithms=("Classif",), h_grid=(5,), n_garnets=40, n_datasets=1)
    sweep = Sweep(**{**sweep.to_json(), "steps": 20})
    out = tmp_path / "out"
    code = (
        "import json; from pathlib import Path; from lfd_torch.experiments import Sweep, run_sweep;"
        f"run_sweep(Sweep(**json.loads({json.dumps(sweep.to_json())!r})), Path({str(out)!r}),"
        " workers=2, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.time() + 120
        workers: dict[int, str] = {}
        while time.time() < deadline:
            procs = _processes()
            workers = {
                pid: start
                for pid, (ppid, _, start) in procs.items()
                if ppid == proc.pid and "spawn_main" in _cmdline(pid)
            }
            results = out / "results.jsonl"
            if len(workers) == 2 and results.exists() and results.read_text().count("\n") >= 1:
                break  # both workers started and the pool is running units
            assert proc.poll() is None, "the sweep ended before its workers were seen"
            time.sleep(0.05)
        assert len(workers) == 2, "no two workers in 120 s"
        children = {
            pid: start for pid, (ppid, _, start) in _processes().items() if ppid == proc.pid
        }  # the workers and multiprocessing's resource tracker
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(p, s) for p, s in workers.items()):
            time.sleep(0.05)
        assert not [p for p, s in workers.items() if _alive(p, s)], "workers outlived the sweep"
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(p, s) for p, s in children.items()):
            time.sleep(0.05)
        assert not [(p, _cmdline(p)) for p, s in children.items() if _alive(p, s)]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever survived (the group of this test)
        except ProcessLookupError:
            pass
        proc.wait()


WATCHED = """
import os, sys, time
from lfd_torch.experiments import runner
if sys.argv[1] == "fallback":
    sys.platform = "darwin"  # not Linux: the parent-watch thread, no prctl
runner._die_with_parent(os.getppid())
print(os.getpid(), flush=True)
time.sleep(60)
"""

MIDDLE = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], stdout=sys.stdout)
time.sleep(60)
"""


@needs_proc
@pytest.mark.parametrize("how", ["prctl", "fallback"])
def test_the_worker_initializer_ends_a_process_whose_parent_dies(how: str) -> None:
    """The initializer alone, without a sweep: a grandchild that ran it dies with its parent,
    through PR_SET_PDEATHSIG on Linux and through the getppid watch elsewhere."""
    if how == "prctl" and not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    proc = subprocess.Popen(
        [sys.executable, "-c", MIDDLE, WATCHED, how],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        child = int(proc.stdout.readline())
        start = _processes()[child][2]
        assert _alive(child, start)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 5
        while time.time() < deadline and _alive(child, start):
            time.sleep(0.05)
        assert not _alive(child, start)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


ORPHAN = """
import sys, time
from lfd_torch.experiments import runner
if sys.argv[1] == "fallback":
    sys.platform = "darwin"
runner._die_with_parent(-5)  # not its parent: the parent died before the initializer ran
time.sleep(10)
print("survived")
"""


@pytest.mark.parametrize("how", ["prctl", "fallback"])
def test_the_initializer_ends_a_worker_whose_parent_is_already_gone(how: str) -> None:
    done = subprocess.run(
        [sys.executable, "-c", ORPHAN, how], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 1 and "survived" not in done.stdout, done


# ---------------------------------------------------------------------------- 5. whole appends


def test_write_all_loops_over_short_writes_and_refuses_a_stuck_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lfd_torch.atomic import write_all

    real, calls = os.write, []

    def short(fd: int, data: bytes) -> int:
        calls.append(len(data))
        return real(fd, bytes(data[:3]))

    monkeypatch.setattr(os, "write", short)
    fd = os.open(tmp_path / "f", os.O_WRONLY | os.O_CREAT)
    try:
        assert write_all(fd, b"0123456789") == 10
        assert calls == [10, 7, 4, 1]
        monkeypatch.setattr(os, "write", lambda fd, data: 0)
        with pytest.raises(OSError, match="short write: 0 of 4 bytes"):
            write_all(fd, b"abcd")
    finally:
        os.close(fd)
    assert (tmp_path / "f").read_bytes() == b"0123456789"


def _records(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    for r in rows:
        r.pop("seconds")
    return rows


def _patch_record_writes(monkeypatch: pytest.MonkeyPatch, fake) -> list[int]:
    """Route the writes to the records file (the one file opened ``O_APPEND``) through
    ``fake(real_write, fd, data, n)``, ``n`` counting them from 1; the sizes asked for."""
    import fcntl

    real, sizes = os.write, []

    def write(fd: int, data: bytes) -> int:
        if not fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_APPEND:
            return real(fd, data)
        sizes.append(len(data))
        return fake(real, fd, bytes(data), len(sizes))

    monkeypatch.setattr(os, "write", write)
    return sizes


def test_a_short_write_of_records_is_completed(
    done: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``os.write`` takes half the first unit's records: the rest follows, the file is whole."""

    def fake(real, fd, data, n):
        return real(fd, data[: len(data) // 2] if n == 1 else data)

    sizes = _patch_record_writes(monkeypatch, fake)
    out = tmp_path / "out"
    assert main([*ARGS, "--out", str(out)]) == 0
    assert len(sizes) == 3 and sizes[1] == sizes[0] - sizes[0] // 2  # the second half, then unit 2
    assert _records(out / "results.jsonl") == _records(done / "results.jsonl")


def test_a_stuck_write_fails_loudly_records_no_half_unit_and_resumes(
    done: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The second unit's write goes half out, then ``os.write`` writes nothing: the sweep stops
    with one line (exit 1), the half is cut off (the first unit stays, whole), a rerun resumes
    to the result of a sweep that never failed."""

    def fake(real, fd, data, n):
        if n == 1:
            return real(fd, data)  # unit 1
        if n == 2:
            return real(fd, data[: len(data) // 2])
        return 0

    _patch_record_writes(monkeypatch, fake)
    out = tmp_path / "out"
    capsys.readouterr()
    assert _cli([*ARGS, "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "could not append 1 records" in line and "short write" in line
    text = (out / "results.jsonl").read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 1  # unit 1 whole, no half of unit 2
    monkeypatch.undo()
    assert main([*ARGS, "--out", str(out)]) == 0
    assert _records(out / "results.jsonl") == _records(done / "results.jsonl")


def test_a_sweep_that_fails_still_lets_the_next_one_lock(tmp_path: Path) -> None:
    """The lock is released when a sweep raises (here: its records file cannot be opened)."""
    out = tmp_path / "out"
    (out / "results.jsonl").mkdir(parents=True)  # a directory where the records go
    with pytest.raises(OSError):
        run_sweep(Sweep(figures=(7,), algorithms=("Classif",), h_grid=(5,)), out, workers=1)
    from lfd_torch.experiments.runner import sweep_lock

    with sweep_lock(out):
        assert (out / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    assert (out / LOCK_FILE).read_text() == ""
