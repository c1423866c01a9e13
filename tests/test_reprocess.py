"""Reprocessing a season of captures (issue 9): real simulated captures (``capture_once`` on a
tiny station) replayed locally and on a Dask ``LocalCluster``; skipping, calibration changes,
corrupt files, and a run killed in the middle of a product."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from plantfuse_station.recordings import reprocess as rp
from plantfuse_station.config import load_station

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
CONFIG = TESTS / "configs" / "reprocess_pushbroom_tiny.yaml"
PLANTS = ("plant-a", "plant-b", "plant-c")
STAGE_MODULES = ["reprocess_stages"]  # tests/reprocess_stages.py
STAGES = ["preview", "reprocess_summary"]  # light: a real stage and a test one
FULL_STAGES = [
    "preview",
    "fusion",
    "traits",
    "reprocess_summary",
]  # with the real fusion and traits


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def season(tmp_path_factory):
    """Three real captures (different plants and scene seeds) in a two-folder season, and a
    calibration file, made once for the module."""
    from plantfuse_station.acquisition.capture import capture_once
    from sim_truth import truth_calibration

    cfg = load_station(CONFIG)
    root = tmp_path_factory.mktemp("season")
    captures = []
    for k, plant in enumerate(PLANTS):
        sim = cfg.simulation.model_copy(update={"seed": 10 + k})
        res = capture_once(
            cfg.model_copy(update={"simulation": sim}),
            plant,
            root / f"week{k // 2 + 1}",
            process=False,
            virtual=True,
        )
        captures.append(Path(res.mcap_path))
    cal = root / "calibration.json"
    truth_calibration(cfg).save(cal)
    return root, captures, cal


def tree_hashes(out: Path) -> dict[str, str]:
    """sha256 of every product file under ``out`` (the run's index and lock excluded)."""
    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file()
        and p.name not in (rp.INDEX_CSV, rp.INDEX_PARQUET, rp.LOCK, rp.WORKER_LOG)
        and p.relative_to(out).parts[0] != rp.HASH_CACHE
    }


def assert_mcap_colours_are_the_ply_colours(folder: Path) -> None:
    import numpy as np
    import plyfile
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap.reader import make_reader

    with open(folder / "products.mcap", "rb") as f:
        msgs = [
            (c.topic, m.data)
            for _, c, m in make_reader(f).iter_messages()
            if c.topic.startswith("/products/cloud/")
        ]
    assert [t for t, _ in msgs] == ["/products/cloud/view00"]
    pc = PointCloud()
    pc.ParseFromString(msgs[0][1])
    off = {fld.name: fld.offset for fld in pc.fields}
    raw = np.frombuffer(pc.data, np.uint8).reshape(-1, pc.point_stride)
    v = plyfile.PlyData.read(str(folder / "cloud.ply"))["vertex"].data
    assert len(raw) == len(v) > 0
    for ch in ("red", "green", "blue"):
        np.testing.assert_array_equal(raw[:, off[ch]], v[ch], err_msg=ch)


def outcomes(report: rp.RunReport) -> dict[str, str]:
    return {Path(r.capture).name: r.outcome for r in report.results}


def run(src, out, **kw) -> rp.RunReport:
    kw.setdefault("stages", STAGES)
    kw.setdefault("stage_modules", STAGE_MODULES)
    return rp.reprocess(src, out, **kw)


# ------------------------------------------------------------------------------ unit
def test_find_captures_dirs_globs_and_exclusions(tmp_path):
    from mcap.writer import Writer

    (tmp_path / "a" / "x").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    for p in ("a/one.mcap", "a/x/two.mcap", "b/one.mcap", "b/notes.txt"):
        (tmp_path / p).write_bytes(b"whatever")
    with open(
        tmp_path / "a" / "x" / "products.mcap", "wb"
    ) as f:  # what live processing writes beside a capture
        w = Writer(f)
        w.start(profile="plantfuse-products", library="test")
        w.finish()
    out = tmp_path / "a" / "products"
    out.mkdir()
    (out / "old.mcap").write_bytes(b"x")

    found = rp.find_captures([tmp_path / "a", str(tmp_path / "b" / "*.mcap")], exclude=[out])
    assert [p.relative_to(tmp_path).as_posix() for p in found] == [
        "a/one.mcap",
        "a/x/two.mcap",
        "b/one.mcap",
    ]
    assert rp.find_captures(str(tmp_path / "**" / "two.mcap")) == [
        (tmp_path / "a/x/two.mcap").resolve()
    ]
    names = rp.product_names(found)
    assert sorted(names.values()) == [
        "a/one",
        "a/x/two",
        "b/one",
    ]  # same file name, two folders: no clash
    assert rp.mcap_profile(tmp_path / "a" / "one.mcap") is None


def test_metrics_flatten_to_json_columns():
    import numpy as np

    m = {
        "traits": {
            "area_cm2": np.float32(3.5),
            "leaves": [{"inc": 10.0}, {"inc": float("nan")}],
            "cube": np.zeros((100, 100)),
        },
        "n": np.int64(4),
        "name": "x",
    }
    flat = rp.flatten_metrics(m)
    assert flat == {
        "n": 4,
        "name": "x",
        "traits.area_cm2": 3.5,
        "traits.leaves.0.inc": 10.0,
        "traits.leaves.1.inc": None,
        "traits.cube.array_shape.0": 100,
        "traits.cube.array_shape.1": 100,
    }
    json.dumps(rp.json_safe(m), allow_nan=False)


def test_run_timings_stay_out_of_the_manifest():
    keep, timing = rp.split_timings(
        {
            "fusion_seconds": 1.2,
            "fusion_points": 13,
            "traits": {"area_cm2": 3.0, "fit_seconds": 0.1},
            "empty": {},
        }
    )
    assert keep == {"fusion_points": 13, "traits": {"area_cm2": 3.0}, "empty": {}}
    assert timing == {"fusion_seconds": 1.2, "traits": {"fit_seconds": 0.1}}


def test_commit_replaces_an_old_product_whole(tmp_path):
    partial = tmp_path / rp.PARTIAL
    partial.mkdir()
    final = tmp_path / "cap"
    final.mkdir()
    (final / "old_only.txt").write_text("old")
    (final / "f.txt").write_text("old")
    new = partial / "cap.tmp"
    new.mkdir()
    (new / "f.txt").write_text("new")
    rp.commit(new, final, partial)
    assert (
        sorted(p.name for p in final.iterdir()) == ["f.txt"]
        and (final / "f.txt").read_text() == "new"
    )
    assert list(partial.iterdir()) == []


def test_capture_digest_is_cached_until_the_file_changes(tmp_path, monkeypatch):
    cap = tmp_path / "c.mcap"
    cap.write_bytes(b"one")
    cache = tmp_path / "out" / rp.HASH_CACHE
    calls = []
    real = rp.sha256_file
    monkeypatch.setattr(rp, "sha256_file", lambda p: calls.append(p) or real(p))

    assert rp.capture_digest(cap, cache) == hashlib.sha256(b"one").hexdigest()
    rp.capture_digest(cap, cache)
    assert len(calls) == 2  # written just now ("racy"): never cached

    monkeypatch.setattr(rp, "RACY_NS", -(10**12))  # as if the file were old
    rp.capture_digest(cap, cache)
    assert rp.capture_digest(cap, cache) == hashlib.sha256(b"one").hexdigest()
    assert len(calls) == 3  # the fourth came from the cache
    rp.capture_digest(cap, cache, rehash=True)
    assert len(calls) == 4
    st = os.stat(cap)
    cap.write_bytes(b"two")  # same size, another mtime
    os.utime(cap, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert rp.capture_digest(cap, cache) == hashlib.sha256(b"two").hexdigest() and len(calls) == 5


def test_a_lost_job_whose_product_this_run_made_counts_as_done(tmp_path):
    import os
    import time

    job = rp.Job("x.mcap", "week1/x", str(tmp_path), None)
    skipped = rp.Result("x.mcap", "week1/x", "skipped", "unchanged")
    (tmp_path / "week1" / "x").mkdir(parents=True)
    manifest = tmp_path / "week1" / "x" / rp.MANIFEST
    manifest.write_text("{}")
    started = time.time_ns() - 10**9  # the run began a second before the product was committed
    assert rp._made_in_this_run(skipped, job, started).outcome == "done"
    os.utime(manifest, ns=(started - 10**9, started - 10**9))  # a product from an earlier run
    assert rp._made_in_this_run(skipped, job, started).outcome == "skipped"
    failed = rp.Result("x.mcap", "week1/x", "failed", "boom")
    assert rp._made_in_this_run(failed, job, started) is failed


def test_sha256_file_streams_in_chunks(tmp_path):
    p = tmp_path / "blob"
    data = os.urandom(3 * 1024 + 17)
    p.write_bytes(data)
    assert rp.sha256_file(p, chunk=1024) == hashlib.sha256(data).hexdigest()


# ------------------------------------------------------------------------------ integration
def test_local_and_dask_give_identical_products_and_rerun_skips(season, tmp_path):
    from dask.distributed import LocalCluster

    root, captures, cal = season
    local = run(root, tmp_path / "local", workers=1, calibration=cal, stages=FULL_STAGES)
    assert outcomes(local) == {c.name: "done" for c in captures}, [r.reason for r in local.results]
    products = tree_hashes(tmp_path / "local")
    for c in captures:  # every product is whole: manifest plus the files it lists, hashes matching
        name = f"{c.parent.name}/{c.stem}"
        manifest = json.loads((tmp_path / "local" / name / rp.MANIFEST).read_text())
        assert manifest["outcome"] == "done" and manifest["capture"]["file"] == c.name
        assert {f"{name}/{k}": v["sha256"] for k, v in manifest["files"].items()} == {
            k: v
            for k, v in products.items()
            if k.startswith(name + "/") and not k.endswith(rp.MANIFEST)
        }
        assert {"preview_rgb.png", "cloud.ply", "cube.hdr", "traits.json", "band_mean.npy"} <= set(
            manifest["files"]
        )
        # the same products folder as a live capture: products.json and products.mcap, whose
        # cloud colours are the PLY's
        assert {"products.json", "products.mcap", "cloud.bands.json"} <= set(manifest["files"])
        pj = json.loads((tmp_path / "local" / name / "products.json").read_text())
        assert pj["files"]["cloud_ply"] == "cloud.ply" and pj["products_mcap"] == "products.mcap"
        assert_mcap_colours_are_the_ply_colours(tmp_path / "local" / name)

    again = run(root, tmp_path / "local", workers=1, calibration=cal, stages=FULL_STAGES)
    assert outcomes(again) == {c.name: "skipped" for c in captures}
    assert tree_hashes(tmp_path / "local") == products

    with LocalCluster(
        n_workers=2,
        processes=True,
        threads_per_worker=1,
        memory_limit="1.5GiB",
        dashboard_address=None,
    ) as cluster:
        dask = run(
            root,
            tmp_path / "dask",
            scheduler=cluster.scheduler_address,
            calibration=cal,
            stages=FULL_STAGES,
        )
    assert dask.executor.startswith("dask")
    assert outcomes(dask) == {c.name: "done" for c in captures}, [r.reason for r in dask.results]
    assert tree_hashes(tmp_path / "dask") == products  # byte for byte, manifests included

    with open(tmp_path / "dask" / rp.INDEX_CSV) as f:
        rows = list(csv.DictReader(f))
    assert [r["plant"] for r in rows] == list(PLANTS)
    assert {r["station"] for r in rows} == {"reprocess-tiny"} and all(
        r["time"].endswith("Z") for r in rows
    )
    assert all(float(r["traits.band_mean_dn"]) > 0 and r["traits.lines"] for r in rows)
    assert all(
        int(r["leaf_count"]) >= 1 and int(r["fusion_points"]) > 0 for r in rows
    )  # the traits stage's
    f_cal = json.loads(cal.read_text())["focal_length_px"]  # the sim's true focal length (issue 15)
    assert all(
        float(r["traits.focal_length_px"]) == f_cal for r in rows
    )  # the override reached the stages


def test_stage_warnings_reach_the_manifest(season, tmp_path):
    root, captures, cal = season
    report = run(captures[0], tmp_path / "w", workers=1, calibration=cal, stages=["reprocess_warn"])
    assert outcomes(report) == {captures[0].name: "done"}
    assert f"stage reprocess_warn: check plant {PLANTS[0]}" in report.results[0].reason
    manifest = json.loads((tmp_path / "w" / captures[0].stem / rp.MANIFEST).read_text())
    assert manifest["warnings"] == [f"stage reprocess_warn: check plant {PLANTS[0]}"]


def test_changed_calibration_reprocesses_everything_and_workers_recycle(season, tmp_path):
    import json as _json

    root, captures, cal = season
    out = tmp_path / "out"
    # one worker retiring after two captures: with a queued backlog this is the ProcessPoolExecutor
    # deadlock of python/cpython#115634 (3.11-3.14); here it must finish, with the worker replaced
    first = run(root, out, workers=1, tasks_per_child=2, calibration=cal)
    assert set(outcomes(first).values()) == {"done"}
    pids = [r.worker for r in first.results]
    assert pids[0] == pids[1] != pids[2]
    assert set(outcomes(run(root, out, workers=1, calibration=cal)).values()) == {"skipped"}

    changed = tmp_path / "calibration-v2.json"
    d = _json.loads(cal.read_text())
    d["focal_length_px"] += 0.5
    changed.write_text(_json.dumps(d, indent=2))
    second = run(root, out, workers=1, calibration=changed)
    assert outcomes(second) == {c.name: "done" for c in captures}
    assert all(r.metrics["traits.focal_length_px"] == d["focal_length_px"] for r in second.results)
    manifest = json.loads((out / f"week1/{captures[0].stem}" / rp.MANIFEST).read_text())
    assert manifest["key"]["calibration_sha256"] == rp.sha256_file(changed)
    # a file the stages read beyond the capture (--input-file) is part of the key too
    geometry = tmp_path / "station.geometry.yaml"
    geometry.write_text("lamps: []\n")
    assert set(
        outcomes(run(root, out, workers=1, calibration=changed, input_files=[geometry])).values()
    ) == {"done"}
    manifest = json.loads((out / f"week1/{captures[0].stem}" / rp.MANIFEST).read_text())
    assert manifest["key"]["input_files"] == [["station.geometry.yaml", rp.sha256_file(geometry)]]
    # a changed stage list is a changed product too; with none, each capture's recorded station
    # config says (processing.stages: [preview])
    assert set(outcomes(run(root, out, workers=1, calibration=changed, stages=None)).values()) == {
        "done"
    }
    manifest = json.loads((out / f"week1/{captures[0].stem}" / rp.MANIFEST).read_text())
    assert manifest["key"]["stages"] == "recorded" and manifest["stages_run"] == ["preview"]


def test_corrupt_files_are_reported_and_the_rest_go_on(season, tmp_path):
    root, captures, cal = season
    src = tmp_path / "src"
    src.mkdir()
    for c in captures[:2]:
        (src / c.name).write_bytes(c.read_bytes())
    (src / "garbage.mcap").write_bytes(os.urandom(5000))
    data = captures[2].read_bytes()
    (src / "truncated.mcap").write_bytes(data[: len(data) // 2])
    (src / "empty.mcap").write_bytes(b"")
    report = run(src, tmp_path / "out", workers=2, calibration=cal)
    got = outcomes(report)
    assert got[captures[0].name] == got[captures[1].name] == "done"
    reasons = {Path(r.capture).name: r.reason for r in report.results}
    assert got["garbage.mcap"] == "failed" and "not an MCAP file" in reasons["garbage.mcap"]
    assert got["empty.mcap"] == "failed" and "not an MCAP file" in reasons["empty.mcap"]
    # cut in half: replay reads what precedes the cut (no lines), the stages fail, the reason says why
    assert got["truncated.mcap"] == "failed" and "truncated" in reasons["truncated.mcap"]
    assert (
        not (tmp_path / "out" / "garbage").exists()
        and not (tmp_path / "out" / "truncated").exists()
    )
    with open(tmp_path / "out" / rp.INDEX_CSV) as f:
        rows = {r["capture"]: r for r in csv.DictReader(f)}
    assert rows["garbage.mcap"]["outcome"] == "failed" and rows["garbage.mcap"]["reason"]
    assert rows[captures[0].name]["outcome"] == "done"
    assert (
        "has no hyperspectral lines" in (tmp_path / "out" / rp.WORKER_LOG).read_text()
    )  # the tracebacks


def test_killed_run_leaves_no_partial_product_and_rerun_completes(season, tmp_path, capsys):
    from plantfuse_station.cli import main

    root, captures, cal = season
    out = tmp_path / "out"
    marker = tmp_path / "hanging"
    args = [
        "reprocess",
        str(root),
        "--out",
        str(out),
        "--calibration",
        str(cal),
        "--stages",
        "reprocess_summary,reprocess_hang",
        "--stage-module",
        "reprocess_stages",
        "--workers",
        "1",
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), str(TESTS)]),
        "REPROCESS_TEST_HANG_PLANT": PLANTS[1],
        "REPROCESS_TEST_HANG_MARKER": str(marker),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "plantfuse_station.cli", *args, "--no-progress"],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 40
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the run never reached the second capture"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the run and its worker processes, mid-product
        proc.wait()
        proc.stderr.close()
    first, second, third = (out / f"{c.parent.name}/{c.stem}" for c in captures)
    assert (first / rp.MANIFEST).exists()  # finished before the kill, whole
    assert not second.exists() and not third.exists()  # half-written: only under .partial
    leftovers = list((out / rp.PARTIAL).iterdir())
    assert leftovers and all(
        (p / "first_half.bin").exists() and not (p / rp.MANIFEST).exists() for p in leftovers
    )

    assert main([*args, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "skipped" in printed and "done" in printed
    for p in (first, second, third):
        manifest = json.loads((p / rp.MANIFEST).read_text())
        assert set(manifest["files"]) == {
            "band_mean.npy",
            "summary.json",
            "first_half.bin",
            "second_half.bin",
            "products.json",
            "products.mcap",
        }
    assert not (out / rp.PARTIAL).exists()
    with open(out / rp.INDEX_CSV) as f:
        assert [r["outcome"] for r in csv.DictReader(f)] == ["skipped", "done", "done"]


def test_a_dying_worker_fails_its_capture_only(season, tmp_path, monkeypatch):
    root, captures, cal = season
    monkeypatch.setenv("REPROCESS_TEST_CRASH_PLANT", PLANTS[1])  # spawned workers inherit it
    report = run(
        root,
        tmp_path / "out",
        workers=2,
        calibration=cal,
        stages=["reprocess_crash", "reprocess_summary"],
    )
    got = outcomes(report)
    assert got[captures[0].name] == "done" and got[captures[1].name] == "failed"
    # the capture running beside the culprit may have committed its product just before the pool
    # broke; rerun one at a time it is then found whole, and still reported done (made in this run)
    assert got[captures[2].name] == "done", report.results[2].reason
    manifest = json.loads(
        (tmp_path / "out" / f"week2/{captures[2].stem}" / rp.MANIFEST).read_text()
    )
    assert manifest["outcome"] == "done" and {"band_mean.npy", "summary.json"} <= set(
        manifest["files"]
    )
    assert "worker process died" in report.results[1].reason
    assert not (tmp_path / "out" / f"week1/{captures[1].stem}").exists()


def test_dask_workers_without_memory_limit_are_warned_about():
    class FakeClient:
        def scheduler_info(self):
            return {
                "workers": {
                    "tcp://a:1": {"nthreads": 1, "memory_limit": 4 << 30},
                    "tcp://b:1": {"nthreads": 4, "memory_limit": 0},
                }
            }

    warnings = rp.check_dask_workers(FakeClient())
    assert len(warnings) == 2 and all("tcp://b:1" in w for w in warnings)
    assert "--nthreads 1" in warnings[0] and "--memory-limit" in warnings[1]


def test_unknown_stage_is_refused_before_any_work(season, tmp_path):
    root, _, _ = season
    with pytest.raises(
        rp.ReprocessError, match=r"unknown stage\(s\) \['fusoin'\]; known: \[.*'preview'"
    ):
        run(root, tmp_path / "out", stages=["preview", "fusoin"])
    assert not (tmp_path / "out").exists()


def test_two_runs_cannot_share_an_output_folder(tmp_path):
    with rp.output_lock(tmp_path):
        with pytest.raises(rp.ReprocessError, match="in use by another reprocess run"):
            with rp.output_lock(tmp_path):
                pass
