"""Merge extraction (paper app. D) on generated raw files with planted merges."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.ngsim.extract import (
    ExtractConfig,
    MergeEpisode,
    extract_merges,
    load_dataset,
    save_dataset,
    split_episodes,
)
from envs.ngsim.loader import load_raw, load_raw_many
from envs.ngsim.tracks import kinematics


@pytest.fixture(scope="module")
def rows(txt_files, tmp_path_factory):
    return load_raw_many(txt_files, cache_dir=tmp_path_factory.mktemp("c"))


@pytest.fixture(scope="module")
def extracted(rows):
    return extract_merges(rows)


def _key(e):
    return (e.period, e.ego_id, e.host_id, e.merge_frame, e.n_steps)


def test_exactly_the_planted_merges(synth, extracted):
    _, truth = synth
    episodes, counts = extracted
    expected = {
        (m.period, m.ego_id, m.host_id, m.merge_frame, m.n_steps) for m in truth.merges
    }
    assert {_key(e) for e in episodes} == expected
    assert counts["episodes"] == len(truth.merges) == len(episodes)
    assert counts["excluded_direct_to_5"] == len(truth.direct_to_5)
    assert counts["no_host"] == len(truth.near_misses)
    assert counts["never_left_ramp"] == len(truth.ramp_only)
    assert counts["candidates"] == len(truth.merges) + len(truth.near_misses)
    assert counts["too_short"] == 0
    egos = {(e.period, e.ego_id) for e in episodes}
    for excluded in (truth.near_misses, truth.direct_to_5, truth.ramp_only):
        assert not egos & set(excluded)
    kinds = {m.kind for m in truth.merges}
    assert {"two_hosts", "late", "short_host", "merge_then_5"} <= kinds


def test_combined_csv_gives_the_same_episodes(csv_file, extracted, cache_dir):
    episodes, _ = extract_merges(load_raw(csv_file, cache_dir=cache_dir))
    assert [_key(e) for e in episodes] == [_key(e) for e in extracted[0]]
    for a, b in zip(episodes, extracted[0], strict=True):
        np.testing.assert_array_equal(a.ego_p, b.ego_p)


def test_host_distance_is_the_rule(synth, rows, extracted):
    """At 13 m the 12.5 m near-misses become merges; at 12 m they are not."""
    _, truth = synth
    wider, counts = extract_merges(rows, host_distance=13.0)
    new = {(e.period, e.ego_id) for e in wider} - {
        (e.period, e.ego_id) for e in extracted[0]
    }
    assert new == set(truth.near_misses)
    assert counts["no_host"] == 0
    for e in wider:
        if (e.period, e.ego_id) in new:
            gap = abs(e.host_p[e.merge_index, 0] - e.ego_p[e.merge_index, 0])
            assert 12.0 < gap < 13.0
    narrow, _ = extract_merges(rows, host_distance=4.0)
    assert len(narrow) < len(extracted[0])


def test_euclidean_metric_is_stricter(rows, extracted):
    eu, _ = extract_merges(rows, distance_metric="euclidean")
    lon = {(e.period, e.ego_id): e.merge_frame for e in extracted[0]}
    for e in eu:  # centre distance >= |dx|: the condition can only hold later
        assert e.merge_frame >= lon[(e.period, e.ego_id)]


def test_host_is_the_closest_and_condition_holds(synth, extracted):
    _, truth = synth
    by_ego = {(m.period, m.ego_id): m for m in truth.merges}
    for e in extracted[0]:
        m = e.merge_index
        assert e.t[m] == 0.0 and e.frame[m] == e.merge_frame
        assert e.ego_lane[m] == 6 and e.host_lane[m] == 6
        assert abs(e.host_p[m, 0] - e.ego_p[m, 0]) < 12.0
        if by_ego[(e.period, e.ego_id)].kind == "late":
            # 17 frames after entering lane 6: before that the host was farther
            assert e.ego_lane[m - 17] == 6 and e.ego_lane[m - 18] == 7
            assert abs(e.host_p[m - 1, 0] - e.ego_p[m - 1, 0]) > 12.0


def test_window_and_kinematics(extracted):
    for e in extracted[0]:
        np.testing.assert_allclose(np.diff(e.t), 0.1, atol=1e-12)
        assert e.t[0] >= -5.0 - 1e-9 and e.t[-1] <= 5.0 + 1e-9
        assert np.all(np.isfinite(e.ego_p)) and np.all(np.isfinite(e.host_v))
        # hosts drive straight along +x: heading 0, velocity along x
        np.testing.assert_allclose(e.host_psi, 0.0, atol=1e-6)
        assert np.all(e.host_v[:, 0] > 0)
        # the ego moves towards smaller Local_X while changing 7 -> 6
        m = e.merge_index
        assert e.ego_psi[m] < 0 and e.ego_v[m, 1] < 0
        np.testing.assert_allclose(
            np.hypot(*e.ego_v.T), np.linalg.norm(e.ego_v, axis=1)
        )


def test_unsmoothed_velocity_is_the_path_derivative(rows):
    episodes, _ = extract_merges(rows, smooth_window=1)
    e = episodes[0]
    # interior points: central differences (the ends use frames outside the window)
    d = np.gradient(e.ego_p, axis=0)[1:-1]
    np.testing.assert_allclose(e.ego_v[1:-1], d / 0.1, atol=1e-9)
    np.testing.assert_allclose(
        e.ego_psi[1:-1], np.arctan2(d[:, 1], d[:, 0]), atol=1e-12
    )


def test_constant_speed_survives_smoothing_at_the_ends(extracted):
    """Hosts drive at constant speed: the smoothed speed is exact up to the ends."""
    for e in extracted[0]:
        speed = e.host_v[:, 0]
        kind_const = np.ptp(np.diff(e.host_p[:, 0])) < 1e-3  # constant-gap hosts
        if kind_const:
            np.testing.assert_allclose(
                speed, np.diff(e.host_p[:, 0]).mean() / 0.1, atol=0.02
            )


def test_window_parameters(rows):
    eps, _ = extract_merges(rows, before=2.0, after=1.0)
    assert {e.n_steps for e in eps} == {31}
    assert all(
        e.t[0] == pytest.approx(-2.0) and e.t[-1] == pytest.approx(1.0) for e in eps
    )
    none, counts = extract_merges(rows, before=0.0, after=0.5, min_duration=1.0)
    assert (
        none == [] and counts["too_short"] == counts["candidates"] - counts["no_host"]
    )


def test_split_deterministic_disjoint_by_ego(extracted):
    eps = extracted[0]
    a = split_episodes(eps, seed=0)
    b = split_episodes(eps, seed=0)
    c = split_episodes(eps, seed=1)
    assert [e.split for e in a] == [e.split for e in b]
    assert [e.split for e in a] != [e.split for e in c]
    sets = {
        s: {(e.period, e.ego_id) for e in a if e.split == s}
        for s in ("train", "val", "test")
    }
    assert sets["train"].isdisjoint(sets["val"]) and sets["train"].isdisjoint(
        sets["test"]
    )
    assert sets["val"].isdisjoint(sets["test"])
    assert sum(map(len, sets.values())) == len(eps)
    n = len(eps)
    assert len(sets["val"]) == round(0.1 * n) and len(sets["test"]) == round(0.1 * n)


def test_split_small_and_order_independent():
    def ep(i: int) -> MergeEpisode:
        z = np.zeros((3, 2))
        return MergeEpisode(
            f"p:{i}",
            "p",
            i,
            100 + i,
            5,
            np.array([-0.1, 0, 0.1]),
            np.array([4, 5, 6]),
            z,
            z,
            np.zeros(3),
            np.full(3, 6),
            z,
            z,
            np.zeros(3),
            np.full(3, 6),
        )

    eps = [ep(i) for i in range(10)]
    s1 = {e.ego_id: e.split for e in split_episodes(eps, seed=4)}
    s2 = {e.ego_id: e.split for e in split_episodes(eps[::-1], seed=4)}
    assert s1 == s2
    assert sorted(s1.values()).count("train") == 8
    three = split_episodes(eps[:3], seed=0)
    assert sorted(e.split for e in three) == ["test", "train", "val"]


def test_save_load_round_trip(extracted, tmp_path):
    eps = split_episodes(extracted[0], seed=0)
    save_dataset(eps, tmp_path, manifest={"note": "x"})
    ds = load_dataset(tmp_path)
    assert len(ds) == len(eps)
    for a, b in zip(eps, ds.episodes, strict=True):
        for f in dataclasses.fields(MergeEpisode):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb)
            else:
                assert va == vb
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["note"] == "x" and man["n_episodes"] == len(eps)
    assert sum(man["splits"].values()) == len(eps)
    assert not list(tmp_path.glob("*.tmp"))


def test_manifest_of_built_dataset(dataset_dir, txt_files, synth):
    ds = load_dataset(dataset_dir)
    man = ds.manifest
    assert [s["name"] for s in man["sources"]] == [p.split("/")[-1] for p in txt_files]
    assert man["counts"]["episodes"] == len(synth[1].merges) == len(ds)
    assert man["parameters"]["host_distance"] == 12.0
    assert man["splits"] == {s: len(ds.split(s)) for s in ("train", "val", "test")}


def test_load_dataset_errors(tmp_path, dataset_dir):
    with pytest.raises(FileNotFoundError, match="data_dir"):
        load_dataset(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=r"manifest\.json"):
        load_dataset(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("manifest.json", "episodes.parquet"):
        (bad / name).write_bytes((dataset_dir / name).read_bytes())
    (bad / "steps.parquet").write_text("not parquet")
    with pytest.raises(ValueError, match="data_dir"):
        load_dataset(bad)


def test_config_validation(rows):
    with pytest.raises(ValueError, match="host_distnace"):
        extract_merges(rows, host_distnace=12)
    with pytest.raises(ValueError, match="host_distance"):
        ExtractConfig(host_distance=0)
    with pytest.raises(ValueError, match="before"):
        ExtractConfig(before=float("nan"))
    with pytest.raises(ValueError, match="smooth_window"):
        ExtractConfig(smooth_window=4)
    with pytest.raises(ValueError, match="distance_metric"):
        ExtractConfig(distance_metric="manhattan")
    with pytest.raises(ValueError, match="split_fractions"):
        ExtractConfig(split_fractions=(0.5, 0.5, 0.5))
    with pytest.raises(TypeError, match="seed"):
        ExtractConfig(seed=1.5)
    with pytest.raises(ValueError, match="lane_id"):
        extract_merges(rows.drop(columns=["lane_id"]))
    cfg = ExtractConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.host_distance = 3.0  # type: ignore[misc]


@settings(max_examples=50, deadline=None)
@given(
    n=st.integers(3, 60),
    w=st.sampled_from([1, 3, 5, 7, 9]),
    p0=st.tuples(st.floats(-500, 500), st.floats(-20, 20)),
    vel=st.tuples(st.floats(0.5, 30), st.floats(-3, 3)),
)
def test_kinematics_exact_for_straight_constant_speed(n, w, p0, vel):
    """Smoothing never biases constant-velocity motion, even at the ends."""
    t = np.arange(n) * 0.1
    p = np.asarray(p0) + t[:, None] * np.asarray(vel)
    v, psi = kinematics(p, w)
    np.testing.assert_allclose(v, np.broadcast_to(vel, v.shape), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(psi, np.arctan2(vel[1], vel[0]), atol=1e-6)


# ------------------------------------------------- whole-dataset writes and checks


def _copy_dataset(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_failed_write_keeps_the_previous_dataset(
    extracted, dataset_dir, tmp_path, monkeypatch
):
    import pandas as pd

    out = _copy_dataset(dataset_dir, tmp_path / "ds")
    (out / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = pd.DataFrame.to_parquet

    def fail_on_steps(self, path, *a, **k):
        if "steps" in str(path):
            raise OSError(28, "No space left on device")
        return real(self, path, *a, **k)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", fail_on_steps)
    eps = split_episodes(extracted[0][:3], seed=0)
    with pytest.raises(OSError, match="No space"):
        save_dataset(eps, out, manifest={})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp dirs
    # a complete write replaces all three files and keeps the other ones
    save_dataset(eps, out, manifest={})
    assert len(load_dataset(out)) == 3
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_mixed_dataset_is_rejected_on_load(extracted, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    eps = split_episodes(extracted[0], seed=0)
    save_dataset(eps[:4], a, manifest={})
    save_dataset(eps[4:9], b, manifest={})
    (b / "episodes.parquet").write_bytes((a / "episodes.parquet").read_bytes())
    with pytest.raises(ValueError, match=r"episodes\.parquet does not match"):
        load_dataset(b)
    (b / "steps.parquet").write_bytes((a / "steps.parquet").read_bytes())
    with pytest.raises(ValueError, match="manifest"):
        load_dataset(b)  # both parquet files of a, manifest of b
    man = json.loads((a / "manifest.json").read_text())
    assert set(man["files"]) == {"episodes.parquet", "steps.parquet"}


def test_legacy_manifest_without_file_hashes_checks_the_steps(extracted, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    eps = split_episodes(extracted[0], seed=0)
    save_dataset(eps[:4], a, manifest={})
    save_dataset(eps[:5], b, manifest={})
    for d in (a, b):
        man = json.loads((d / "manifest.json").read_text())
        del man["files"]
        (d / "manifest.json").write_text(json.dumps(man))
    assert len(load_dataset(a)) == 4
    (b / "steps.parquet").write_bytes((a / "steps.parquet").read_bytes())
    with pytest.raises(ValueError, match="steps"):
        load_dataset(b)


def test_no_ramp_lanes_never_replaces_a_dataset(txt_files, dataset_dir, tmp_path):
    import pandas as pd

    from envs.ngsim.extract import build_dataset
    from envs.ngsim.loader import RAW_COLUMNS
    from envs.ngsim.synthetic import write_txt

    raw = pd.read_csv(txt_files[0], sep=r"\s+", header=None, names=list(RAW_COLUMNS))
    no_ramp = tmp_path / "trajectories-0400-0415.txt"
    write_txt(raw[raw["Lane_ID"] != 7], no_ramp)
    out = _copy_dataset(dataset_dir, tmp_path / "ds")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match=r"ramp lane \(Lane_ID 7\)"):
        build_dataset([no_ramp], out, cache=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(ValueError, match="empty"):
        save_dataset([], out, manifest={})
    ds = build_dataset([no_ramp], out, cache=False, force=True)
    assert len(ds) == 0 and ds.manifest["counts"]["ramp_starters"] == 0


def test_replace_without_renameat2_falls_back_to_two_renames(
    extracted, tmp_path, monkeypatch
):
    from envs.ngsim import storage

    monkeypatch.setattr(storage, "_exchange", lambda a, b: False)
    eps = split_episodes(extracted[0], seed=0)
    save_dataset(eps[:2], tmp_path / "ds", manifest={})
    save_dataset(eps[:3], tmp_path / "ds", manifest={})
    assert len(load_dataset(tmp_path / "ds")) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]
