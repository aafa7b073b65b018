"""Archives are read member by member: the real cause named, nothing inflated before it is checked.

Each case of a hostile or broken file gets one :class:`DataError` line (for demonstrations) or
``ValueError`` (for ``mdp.npz``); a fuzz test over archive members, dtypes, shapes and values
checks that the loader either loads valid data or refuses in one line, and never crashes.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfd_torch.data import ALL_FIELDS, DataError, Transitions
from lfd_torch.envs import Garnet, make_garnet
from lfd_torch.npz import NpzError, read_npz


def _arrays() -> dict[str, np.ndarray]:
    return {
        "states": np.array([0, 1, 2]),
        "actions": np.array([0, 1, 0]),
        "next_states": np.array([1, 2, 0]),
        "trajectory_ids": np.zeros(3, dtype=np.int64),
        "steps": np.arange(3),
    }


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _zip(path: Path, members: list[tuple[str, bytes]]) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return path


def test_duplicate_member_names_are_refused(tmp_path: Path) -> None:
    members = [(f"{k}.npy", _npy(v)) for k, v in _arrays().items()]
    members.append(("states.npy", _npy(np.array([2, 2, 2]))))
    with pytest.warns(UserWarning, match="Duplicate name"):
        path = _zip(tmp_path / "dup.npz", members)
    with pytest.raises(DataError, match="two members named 'states.npy'"):
        Transitions.load(path)


def test_a_declared_size_above_the_budget_is_refused_before_inflating(tmp_path: Path) -> None:
    # a header that declares 10^10 int64 values (80 GB) followed by a few bytes
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<i8", "fortran_order": False, "shape": (10**10,)}
    )
    members = [(f"{k}.npy", _npy(v)) for k, v in _arrays().items() if k != "states"]
    path = _zip(tmp_path / "bomb.npz", [("states.npy", buf.getvalue() + b"\0" * 64), *members])
    with pytest.raises(DataError, match=r"declare more than 4.0 GiB \(at 'states'"):
        Transitions.load(path)
    # and a budget the caller sets
    small = tmp_path / "ok.npz"
    Transitions.from_numpy(**_arrays()).save(small)
    with pytest.raises(DataError, match="declare more than"):
        Transitions.load(small, max_bytes=16)


def test_the_real_cause_is_named(tmp_path: Path) -> None:
    good = tmp_path / "good.npz"
    Transitions.from_numpy(**_arrays()).save(good)
    text = tmp_path / "text.npz"
    text.write_text("states,actions\n")
    with pytest.raises(DataError, match="is not a zip archive, not an .npz archive"):
        Transitions.load(text)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"JUNK" + good.read_bytes())
    with pytest.raises(DataError, match="bytes before the archive"):
        Transitions.load(junk)
    with pytest.raises(DataError, match="is a directory"):
        Transitions.load(tmp_path)
    fifo = tmp_path / "fifo.npz"
    os.mkfifo(fifo)
    with pytest.raises(DataError, match="not a regular file"):
        Transitions.load(fifo)
    with pytest.raises(DataError, match="no such file"):
        Transitions.load(tmp_path / "missing.npz")
    single = tmp_path / "single.npz"
    np.save(single.with_suffix(".npy"), np.zeros(3))
    os.replace(single.with_suffix(".npy"), single)
    with pytest.raises(DataError, match="a single .npy array"):
        Transitions.load(single)
    other = _zip(tmp_path / "other.npz", [("readme.txt", b"hello")])
    with pytest.raises(DataError, match="'readme.txt' is not a .npy array"):
        Transitions.load(other)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_permission_denied_is_named(tmp_path: Path) -> None:
    path = tmp_path / "locked.npz"
    Transitions.from_numpy(**_arrays()).save(path)
    path.chmod(0)
    with pytest.raises(DataError, match="permission denied"):
        Transitions.load(path)


def test_garnet_load_refuses_a_nan_discount(tmp_path: Path) -> None:
    g = make_garnet(2, seed=0)
    g.save(tmp_path / "mdp.npz")
    arrays = read_npz(tmp_path / "mdp.npz")
    for bad in (np.nan, 1.0, -0.5):
        arrays["gamma"] = np.asarray(bad)
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(ValueError, match=r"gamma must be a number in \[0, 1\)"):
            Garnet.load(tmp_path / "bad.npz")


def test_read_npz_reads_what_numpy_wrote(tmp_path: Path) -> None:
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array(True)}
    np.savez_compressed(tmp_path / "x.npz", **arrays)
    got = read_npz(tmp_path / "x.npz")
    assert set(got) == {"a", "b"}
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)
    assert set(read_npz(tmp_path / "x.npz", names=["a"])) == {"a"}
    with pytest.raises(NpzError):
        read_npz(tmp_path / "nothing.npz")


# --------------------------------------------------------------------------- fuzz
_dtypes = st.sampled_from(
    [np.int64, np.int32, np.uint8, np.float32, np.float64, np.bool_, np.complex64, "U3"]
)


@st.composite
def _member(draw: st.DrawFn, name: str) -> np.ndarray:
    dtype = draw(_dtypes)
    shape = draw(st.sampled_from([(3,), (0,), (2,), (3, 2), (3, 1), ()]))
    if dtype == "U3":
        return np.full(shape, "abc")
    values = draw(st.sampled_from(["zeros", "range", "negative", "nan", "big"]))
    n = int(np.prod(shape))
    base = {
        "zeros": np.zeros(n),
        "range": np.arange(n) % 3,
        "negative": -np.arange(n) - 1,
        "nan": np.full(n, np.nan),
        "big": np.full(n, 2.0**40),
    }[values]
    with np.errstate(invalid="ignore", over="ignore"):
        if np.dtype(dtype).kind in "iub" and values == "nan":
            base = np.zeros(n)
        return base.astype(dtype).reshape(shape)


@st.composite
def _archive(draw: st.DrawFn) -> dict[str, np.ndarray]:
    keys = draw(st.lists(st.sampled_from([*ALL_FIELDS, "extra"]), unique=True, max_size=8))
    good = dict(_arrays(), terminated=np.zeros(3, bool), truncated=np.zeros(3, bool))
    out = {}
    for k in keys:
        out[k] = good[k] if draw(st.booleans()) and k in good else draw(_member(k))
    return out


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(arrays=_archive())
def test_fuzz_the_loader_loads_or_refuses_in_one_line(arrays: dict, tmp_path: Path) -> None:
    path = tmp_path / "fuzz.npz"
    np.savez_compressed(path, **arrays)
    try:
        data = Transitions.load(path)
    except DataError as err:
        assert "\n" not in str(err) and str(err)
        return
    # loaded: a valid data set whose arrays are the file's
    data.validate()
    for k in ALL_FIELDS:
        if k in arrays:
            assert np.array_equal(data.as_numpy()[k], arrays[k])
