"""Raw NGSIM loader: formats, units, duplicates, periods, errors, cache."""

from __future__ import annotations

import os
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.ngsim import loader, raw
from envs.ngsim.loader import (
    FT_TO_M,
    RAW_COLUMNS,
    NGSIMFormatError,
    find_sample,
    load_raw,
    load_raw_many,
    load_sample,
)
from envs.ngsim.synthetic import PERIOD_START_MS, generate_period, write_txt


def _raw_txt(path: str) -> pd.DataFrame:
    """Independent reference read of a text file, in feet."""
    return pd.read_csv(path, sep=r"\s+", header=None, names=list(RAW_COLUMNS))


def test_txt_units_are_exact_feet_to_metres(txt_files, cache_dir):
    raw = _raw_txt(txt_files[0]).drop_duplicates()
    raw = raw.sort_values(["Vehicle_ID", "Frame_ID"], ignore_index=True)
    df = load_raw(txt_files[0], cache_dir=cache_dir)
    assert FT_TO_M == 0.3048
    assert len(df) == len(raw)
    lengths = ("Local_X", "Local_Y", "Global_X", "Global_Y", "v_Length", "v_Width")
    for col in (*lengths, "Space_Headway", "v_Vel", "v_Acc"):
        np.testing.assert_array_equal(
            df[col.lower()].to_numpy(), raw[col].to_numpy() * 0.3048
        )
    # not converted: ids, times, time headway
    np.testing.assert_array_equal(
        df["global_time"].to_numpy(), raw["Global_Time"].to_numpy()
    )
    np.testing.assert_array_equal(
        df["time_headway"].to_numpy(), raw["Time_Headway"].to_numpy()
    )
    assert df["vehicle_id"].dtype == np.int32 and df["lane_id"].dtype == np.int16


def test_duplicates_dropped_and_keys_unique(synth, txt_files, cache_dir):
    _, truth = synth
    df = load_raw(txt_files[0], cache_dir=cache_dir)
    meta = df.attrs["ngsim"]
    assert meta["rows_read"] == truth.rows["0400-0415"]
    assert meta["duplicates_dropped"] == truth.n_duplicates
    assert len(df) == truth.rows["0400-0415"] - truth.n_duplicates
    assert not df.duplicated(["period", "vehicle_id", "frame_id"]).any()


def test_period_from_file_name_and_id_restart(txt_files, cache_dir):
    df = load_raw_many(txt_files, cache_dir=cache_dir)
    assert sorted(df["period"].unique()) == ["0400-0415", "0500-0515"]
    ids = [set(g["vehicle_id"]) for _, g in df.groupby("period", observed=True)]
    assert 1 in ids[0] and 1 in ids[1]  # Vehicle_ID restarts per period
    # the same id in two periods is two vehicles with overlapping frame numbers
    both = df[df["vehicle_id"] == 1]
    assert both.groupby("period", observed=True)["frame_id"].min().nunique() >= 1
    assert not df.duplicated(["period", "vehicle_id", "frame_id"]).any()


def test_combined_csv_equals_txt_files(txt_files, csv_file, cache_dir):
    """Only I-80 rows; periods derived from Global_Time match the file names."""
    from_txt = load_raw_many(txt_files, cache_dir=cache_dir)
    from_csv = load_raw(csv_file, cache_dir=cache_dir)
    assert from_csv.attrs["ngsim"]["format"] == "csv"
    assert from_csv.attrs["ngsim"]["periods"] == ["0400-0415", "0500-0515"]
    a = from_txt.assign(period=from_txt["period"].astype(str)).reset_index(drop=True)
    b = from_csv.assign(period=from_csv["period"].astype(str)).reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b, check_categorical=False)


def test_period_label_from_global_time():
    t0 = PERIOD_START_MS["0500-0515"]  # 17:00 PDT
    # vehicle 1 in 17:00-17:15, vehicle 1 again in 17:15-17:30 (id restart);
    # vehicle 2 starts at 17:14:59.5 and runs across the bin edge: one period.
    vid = np.array([1, 1, 1, 1, 2, 2, 2, 2])
    gt = np.array(
        [
            t0,
            t0 + 100,
            t0 + 900_000 + 5000,
            t0 + 900_000 + 5100,
            t0 + 899_500,
            t0 + 899_600,
            t0 + 900_100,
            t0 + 900_200,
        ]
    )
    labels = raw.periods_from_time(vid, gt)
    assert list(labels) == ["0500-0515"] * 2 + ["0515-0530"] * 2 + ["0500-0515"] * 4
    start = np.array([PERIOD_START_MS["0400-0415"]])
    assert raw.periods_from_time(np.array([7]), start)[0] == "0400-0415"


def test_chunked_load_equals_single_chunk_and_is_bounded(tmp_path):
    df, _, _ = generate_period("0400-0415", np.random.default_rng(1), n_background=200)
    n_dup = len(df.iloc[::997])
    df = pd.concat([df, df.iloc[::997]]).sort_index(
        kind="stable"
    )  # duplicates across chunks
    path = tmp_path / "trajectories-0400-0415.txt"
    write_txt(df, path)
    whole = load_raw(path, cache=False, chunksize=10**7)
    tracemalloc.start()
    try:
        chunked = load_raw(path, cache=False, chunksize=1013)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    pd.testing.assert_frame_equal(whole, chunked)
    assert chunked.attrs["ngsim"]["duplicates_dropped"] == n_dup
    # a string-typed read of the whole file needs >200 B/row; the typed, chunked
    # parse stays near the final table (~110 B/row) plus concat/sort copies
    per_row = peak / len(df)
    assert per_row < 600, f"peak {peak / 1e6:.1f} MB for {len(df)} rows"


# ----------------------------------------------------------------------- errors


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _csv_header(
    drop: str | None = None, rename: tuple[str, str] | None = None
) -> list[str]:
    cols = [*RAW_COLUMNS, "Location"]
    if drop:
        cols.remove(drop)
    if rename:
        cols[cols.index(rename[0])] = rename[1]
    return cols


def _csv(path: Path, cols: list[str], rows: list[list[str]]) -> Path:
    return _write(
        path, "\n".join([",".join(cols), *(",".join(r) for r in rows)]) + "\n"
    )


_GOOD_ROW = [
    "1",
    "10",
    "100",
    "1113433201000",
    "60.0",
    "300.0",
    "6042060.0",
    "2133300.0",
    "15.0",
    "6.0",
    "2",
    "30.0",
    "0.5",
    "6",
    "0",
    "0",
    "0.0",
    "0.0",
]


def _assert_error(exc: pytest.ExceptionInfo, path: Path, column: str | None) -> None:
    assert isinstance(exc.value, ValueError)
    assert exc.value.path == str(path)
    assert str(path) in str(exc.value)
    assert exc.value.column == column
    if column is not None:
        assert repr(column) in str(exc.value)


@pytest.mark.parametrize("missing", ["v_Vel", "Location", "Vehicle_ID"])
def test_csv_missing_column(tmp_path, cache_dir, missing):
    cols = _csv_header(drop=missing)
    row = [*_GOOD_ROW, "i-80"]
    row = [
        v for c, v in zip([*RAW_COLUMNS, "Location"], row, strict=True) if c != missing
    ]
    path = _csv(tmp_path / "bad.csv", cols, [row])
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, missing)
    assert not cache_dir.exists() or not any(cache_dir.iterdir())


def test_csv_renamed_column(tmp_path, cache_dir):
    path = _csv(
        tmp_path / "renamed.csv",
        _csv_header(rename=("Local_Y", "LocalY")),
        [[*_GOOD_ROW, "i-80"]],
    )
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Local_Y")


def test_csv_header_case_insensitive(tmp_path, cache_dir):
    cols = [c.lower() for c in _csv_header()]
    path = _csv(
        tmp_path / "lower.csv", cols, [[*_GOOD_ROW, "I-80"], [*_GOOD_ROW, "us-101"]]
    )
    df = load_raw(path, cache_dir=cache_dir)
    assert len(df) == 1 and df["local_y"].iloc[0] == 300.0 * 0.3048


def test_csv_non_numeric_value(tmp_path, cache_dir):
    bad = list(_GOOD_ROW)
    bad[RAW_COLUMNS.index("v_Acc")] = "fast"
    path = _csv(
        tmp_path / "nonnum.csv", _csv_header(), [[*_GOOD_ROW, "i-80"], [*bad, "i-80"]]
    )
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "v_Acc")
    assert exc.value.line == 3
    assert not cache_dir.exists() or not any(cache_dir.iterdir())


def test_csv_missing_value(tmp_path, cache_dir):
    bad = list(_GOOD_ROW)
    bad[RAW_COLUMNS.index("Lane_ID")] = ""
    path = _csv(tmp_path / "na.csv", _csv_header(), [[*bad, "i-80"]])
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Lane_ID")


@pytest.mark.parametrize(
    ("column", "value"),
    [("Space_Headway", ""), ("Global_X", "inf"), ("Vehicle_ID", "99999999999")],
)
def test_csv_missing_inf_or_out_of_range(tmp_path, cache_dir, column, value):
    bad = list(_GOOD_ROW)
    bad[RAW_COLUMNS.index(column)] = value
    path = _csv(
        tmp_path / "v.csv", _csv_header(), [[*_GOOD_ROW, "i-80"], [*bad, "i-80"]]
    )
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, column)
    assert exc.value.line == 3


def test_csv_without_i80_rows(tmp_path, cache_dir):
    path = _csv(tmp_path / "us101.csv", _csv_header(), [[*_GOOD_ROW, "us-101"]])
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Location")


def test_txt_non_numeric_value(tmp_path, cache_dir):
    rows = [" ".join(_GOOD_ROW)] * 3
    bad = list(_GOOD_ROW)
    bad[RAW_COLUMNS.index("Local_X")] = "abc"
    path = _write(
        tmp_path / "trajectories-0400-0415.txt",
        "\n".join([*rows, " ".join(bad)]) + "\n",
    )
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Local_X")
    assert exc.value.line == 4


def test_txt_float_in_integer_column(tmp_path, cache_dir):
    bad = list(_GOOD_ROW)
    bad[RAW_COLUMNS.index("Frame_ID")] = "10.5"
    path = _write(tmp_path / "t.txt", " ".join(_GOOD_ROW) + "\n" + " ".join(bad) + "\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Frame_ID")


def test_txt_wrong_column_count(tmp_path, cache_dir):
    path = _write(tmp_path / "short.txt", " ".join(_GOOD_ROW[:12]) + "\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, RAW_COLUMNS[12])


def test_txt_ragged_row(tmp_path, cache_dir):
    path = _write(
        tmp_path / "ragged.txt",
        " ".join(_GOOD_ROW) + "\n" + " ".join([*_GOOD_ROW, "7"]) + "\n",
    )
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    assert exc.value.path == str(path) and exc.value.column is not None
    assert exc.value.line == 2


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_empty_file(tmp_path, cache_dir, text):
    path = _write(tmp_path / "empty.txt", text)
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Vehicle_ID")
    assert "empty" in str(exc.value)


def test_not_ngsim_file(tmp_path, cache_dir):
    path = _write(tmp_path / "notes.txt", "hello world this is not ngsim\n1 2 3\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    _assert_error(exc, path, "Vehicle_ID")
    other = _write(tmp_path / "table.csv", "a,b,c\n1,2,3\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(other, cache_dir=cache_dir)
    _assert_error(exc, other, "Vehicle_ID")


def test_missing_file_and_bad_chunksize(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.txt"):
        load_raw(tmp_path / "nope.txt")
    with pytest.raises(ValueError, match="chunksize"):
        load_raw(tmp_path / "nope.txt", chunksize=0)
    with pytest.raises(ValueError, match="paths"):
        load_raw_many([])


# ------------------------------------------------------------------------ cache


def test_second_load_uses_cache(txt_files, tmp_path, monkeypatch):
    cdir = tmp_path / "c"
    first = load_raw(txt_files[1], cache_dir=cdir)
    assert first.attrs["ngsim"]["from_cache"] is False
    files = list(cdir.iterdir())
    assert len(files) == 1 and files[0].suffix == ".parquet"
    assert not [f for f in files if f.name.endswith(".tmp")]

    def boom(*a, **k):
        raise AssertionError("parsed again instead of using the cache")

    monkeypatch.setattr(loader, "_parse", boom)
    second = load_raw(txt_files[1], cache_dir=cdir)
    assert second.attrs["ngsim"]["from_cache"] is True
    assert (
        second.attrs["ngsim"]["duplicates_dropped"]
        == first.attrs["ngsim"]["duplicates_dropped"]
    )
    pd.testing.assert_frame_equal(first, second)
    with pytest.raises(AssertionError, match="parsed again"):
        load_raw(txt_files[1], cache=False)


def test_cache_invalidated_by_mtime(tmp_path):
    df, _, _ = generate_period("0400-0415", np.random.default_rng(2), n_background=5)
    path = tmp_path / "trajectories-0400-0415.txt"
    write_txt(df, path)
    cdir = tmp_path / "c"
    load_raw(path, cache_dir=cdir)
    write_txt(df.iloc[:100], path)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = load_raw(path, cache_dir=cdir)
    assert again.attrs["ngsim"]["from_cache"] is False
    assert len(again) == 100


def test_failed_cache_write_leaves_nothing(txt_files, tmp_path, monkeypatch):
    cdir = tmp_path / "c"

    def fail(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", fail)
    with pytest.raises(OSError, match="disk full"):
        load_raw(txt_files[0], cache_dir=cdir)
    assert list(cdir.iterdir()) == []


# ----------------------------------------------------------------- real sample


def test_real_sample_loads_with_plausible_speeds():
    path = find_sample()
    if path is None:
        pytest.skip("real NGSIM sample not present (set PCBF_NGSIM_SAMPLE)")
    df = load_sample(path)
    assert len(df) > 1000
    v = df["v_vel"].to_numpy()
    assert np.all(np.isfinite(v))
    assert v.min() >= 0.0 and v.max() <= 40.0
    assert 2.0 < np.median(v) < 25.0
    assert set(df["lane_id"].unique()) <= {1, 2, 3}
    assert np.allclose(np.diff(np.sort(df["frame_id"].unique()))[:10], 1)


def test_sample_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("PCBF_NGSIM_SAMPLE", str(tmp_path / "absent.csv.gz"))
    assert find_sample() is None
    with pytest.raises(FileNotFoundError):
        load_sample()
    bad = tmp_path / "s.csv"
    bad.write_text("pair_id,time\na,1\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_sample(bad)
    assert exc.value.column == "duration"


def test_gzip_text_file(tmp_path, txt_files):
    import gzip

    gz = tmp_path / "trajectories-0400-0415.txt.gz"
    gz.write_bytes(gzip.compress(Path(txt_files[0]).read_bytes()))
    a = load_raw(gz, cache=False)
    b = load_raw(txt_files[0], cache=False)
    pd.testing.assert_frame_equal(a, b)


_finite = st.floats(-5000, 5000, allow_nan=False, allow_subnormal=False)
# v_Vel is a speed: plausible values only (implausible ones are rejected)
_speed = st.floats(0, 150, allow_nan=False, allow_subnormal=False)


@settings(max_examples=25, deadline=None)
@given(
    rows=st.lists(
        st.tuples(
            st.integers(1, 3000),
            st.integers(1, 9000),
            _finite,
            _finite,
            _speed,
            st.integers(1, 7),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_txt_round_trip_property(tmp_path_factory, rows):
    """Any numeric rows written in the raw format load back exactly, in metres."""
    path = tmp_path_factory.mktemp("prop") / "trajectories-0500-0515.txt"
    lines = []
    for vid, frame, x, y, v, lane in rows:
        vals = [
            vid,
            frame,
            10,
            1113436800000 + 100 * frame,
            f"{x:.3f}",
            f"{y:.3f}",
            0,
            0,
            15,
            6,
            2,
            f"{v:.3f}",
            0,
            lane,
            0,
            0,
            0,
            0,
        ]
        lines.append(" ".join(map(str, vals)))
    path.write_text("\n".join(lines) + "\n")
    df = load_raw(path, cache=False)
    ref = pd.DataFrame(
        [
            (vid, frame, float(f"{x:.3f}"), float(f"{y:.3f}"), float(f"{v:.3f}"), lane)
            for vid, frame, x, y, v, lane in rows
        ],
        columns=["vehicle_id", "frame_id", "x", "y", "v", "lane"],
    ).drop_duplicates()
    ref = ref.drop_duplicates(["vehicle_id", "frame_id"])
    assert len(df) == len(ref)
    ref = ref.sort_values(["vehicle_id", "frame_id"], ignore_index=True)
    np.testing.assert_array_equal(df["local_x"], ref["x"] * 0.3048)
    np.testing.assert_array_equal(df["local_y"], ref["y"] * 0.3048)
    np.testing.assert_array_equal(df["v_vel"], ref["v"] * 0.3048)
    np.testing.assert_array_equal(df["lane_id"], ref["lane"])
    assert set(df["period"]) == {"0500-0515"}


# ------------------------------------------------------- corrupt files, plausibility


def _synthetic_txt(tmp_path: Path) -> Path:
    df, _, _ = generate_period("0400-0415", np.random.default_rng(2), n_background=3)
    path = tmp_path / "trajectories-0400-0415.txt"
    write_txt(df, path)
    return path


@pytest.mark.parametrize("damage", ["truncated", "corrupt", "header"])
def test_damaged_gzip_names_the_file(tmp_path, damage):
    import gzip

    blob = bytearray(gzip.compress(_synthetic_txt(tmp_path).read_bytes()))
    if damage == "truncated":
        blob = blob[: len(blob) // 2]
    elif damage == "corrupt":
        blob[20:60] = bytes(range(40))  # inside the first deflate block
    else:
        blob[:2] = b"xx"  # not a gzip magic number
    gz = tmp_path / "trajectories-0400-0415.txt.gz"
    gz.write_bytes(bytes(blob))
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(gz, cache=False)
    assert str(gz) in str(exc.value)


def _scaled(tmp_path: Path, cols: dict[str, float]) -> Path:
    df = pd.read_csv(
        _synthetic_txt(tmp_path), sep=r"\s+", header=None, names=list(RAW_COLUMNS)
    )
    for col, factor in cols.items():
        df[col] = df[col] * factor
    out = tmp_path / "trajectories-0500-0515.txt"
    write_txt(df, out)
    return out


@pytest.mark.parametrize(
    ("scale", "column", "needle"),
    [
        # positions and sizes x1e6 (e.g. a unit mix-up in an export)
        (
            dict.fromkeys(("Local_X", "Local_Y", "v_Length", "v_Width"), 1e6),
            "Local_X",
            "feet",
        ),
        # already metric: the lengths are 0.3048 of what feet would give
        ({c: FT_TO_M for c in raw.FEET_COLUMNS}, "v_Length", "already metric"),
    ],
)
def test_implausible_units_are_rejected(tmp_path, scale, column, needle):
    path = _scaled(tmp_path, scale)
    with pytest.raises(NGSIMFormatError, match=needle) as exc:
        load_raw(path, cache=False)
    assert exc.value.column == column and str(path) in str(exc.value)


def test_implausible_speed_names_the_line(tmp_path):
    path = _synthetic_txt(tmp_path)
    lines = path.read_text().splitlines()
    fields = lines[6].split()
    fields[RAW_COLUMNS.index("v_Vel")] = "1e30"
    lines[6] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(NGSIMFormatError, match="implausible speed") as exc:
        load_raw(path, cache=False)
    assert exc.value.column == "v_Vel" and exc.value.line == 7


def test_garbage_bytes_are_not_echoed_raw(tmp_path, cache_dir):
    path = tmp_path / "junk.txt"
    path.write_bytes(b"\x1b[2J\xff\xfe\x00\x07 abc,def\n1 2\n")
    with pytest.raises(NGSIMFormatError) as exc:
        load_raw(path, cache_dir=cache_dir)
    msg = str(exc.value)
    assert "\x1b" not in msg and "\ufffd" not in msg and "\x00" not in msg
    assert msg.isprintable()


def test_atomic_write_respects_umask_and_cleans_up(tmp_path):
    old = os.umask(0o022)
    try:
        out = loader.atomic_write(tmp_path / "a.txt", "hello")
    finally:
        os.umask(old)
    assert out.read_text() == "hello"
    assert out.stat().st_mode & 0o777 == 0o644

    def fail(p: Path) -> None:
        p.write_text("partial")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space") as exc:
        loader.atomic_write(tmp_path / "a.txt", fail)
    assert exc.value.filename == str(out)  # a full disk names the file
    assert out.read_text() == "hello"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
