"""Shared fixtures. Tests run on virtual time (drivers.sim.timeloop.run) and small sim configs."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# station locks, sockets and status copies go to this session's own runtime folder: a test run
# never meets (nor blocks) a daemon or another test run on the same machine
os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="pf-run-")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
TEST_CONFIGS = Path(__file__).resolve().parent / "configs"


@pytest.fixture
def pushbroom_cfg():
    from plantfuse_station.config import load_station

    return load_station(CONFIGS / "pushbroom.sim.yaml")


@pytest.fixture
def snapshot_cfg():
    from plantfuse_station.config import load_station

    return load_station(CONFIGS / "snapshot.sim.yaml")


# ------------------------------------------------------------------------------ the quick subset
# `bash scripts/test.sh --quick` runs `-m "not slow"`. A module (or one test, "module::test") is slow
# when it needs a capture (live, through the daemon or the CLI), a full-size sim station's frames,
# a calibration or model fit, real time (vendor SDK emulation, signals) or a browser. The full suite
# runs them all as before. tests/test_slow_marks.py fails when a module that captures is not listed.
SLOW: dict[str, str] = {
    "test_heads_capture.py::test_two_head_capture_records_both_heads_with_no_line_lost": (
        "captures the tiny two-head station"
    ),
    "test_heads_capture.py::test_replay_reads_each_head": "replays the two-head capture",
    "test_heads_capture.py::test_events_name_the_side_heads_scan": "reads the two-head capture",
    "test_heads_capture.py::test_sigterm_mid_scan_of_two_heads_ends_safe_with_every_recorded_line": (
        "captures the tiny two-head station and interrupts it"
    ),
    "test_heads_fusion.py::test_fusion_stage_merges_both_heads_with_provenance": (
        "captures a two-head scan of the whole plant and fuses both heads"
    ),
    "test_daemon_clock.py": "runs the daemon on the simulated station",
    "test_disk_full.py": "captures onto a small tmpfs that fills, and the daemon pausing",
    "test_fusion_footprint.py": "fuses a full-size capture with and without the scan footprint",
    "test_pictures.py": "renders every picture of processed captures of both families",
    "test_plant_ids.py": "runs the daemon and captures with checked plant ids",
    "test_station_lock.py": "daemons and captures contending for the station lock",
    "test_terminal_output.py": "captures and a daemon thread, their terminal output",
    "test_web_page_truth.py": "a daemon and the page in chromium",
    "test_calibration_range.py": "gauge scans of the full-size pushbroom station and model fits",
    "test_calibration_shipped.py": "regenerates the shipped calibration from a full-size gauge scan",
    "test_calibration_sim.py": "gauge captures and model fits",
    "test_color_intrinsics.py": "chessboard views and intrinsics fits",
    "test_correction_model.py": "trains the reference model",
    "test_correction_pushbroom_reference.py": "hemisphere captures and reference training",
    "test_correction_sim.py": "calibration, reference training and captures",
    "test_daemon_abort.py": "captures aborted in every phase",
    "test_daemon_capture.py": "full captures of both families, processed",
    "test_capture_overlap.py": "captures of the small one- and two-head stations, interrupted and faulted",
    "test_daemon_contract.py": "a daemon in a subprocess taking captures",
    "test_daemon_replay.py": "captures replayed through the CLI",
    "test_daemon_schedule.py": "a daemon running scheduled captures",
    "test_devices_bringup.py": "vendor SDK emulation in real time",
    "test_emulated_stations.py": "real-time captures through the vendor SDK emulation",
    "test_faults_daemon.py": "captures with device faults through the daemon",
    "test_faults_mcap.py": "a capture per damage variant",
    "test_faults_recording.py": "captures with recording faults",
    "test_faults_replay.py": "a capture, damaged and replayed",
    "test_faults_serial.py": "captures over a faulty serial line",
    "test_faults_soak.py": "many captures with random faults",
    "test_flyscan.py": "captures in both directions and triggers",
    "test_fusion_sim.py": "full-size captures fused",
    "test_segmentation_plants.py": (
        "captures two generated plants on the small station with the full-size ToF (~40 s)"
    ),
    "test_inspect_summary.py": "a processed capture and its products file",
    "test_interrupts.py": "real-time captures interrupted by signals",
    "test_intrinsics_calibration.py": "chessboard views and intrinsics fits",
    "test_lamp_calibration.py": "hemisphere images of the full-size snapshot station",
    "test_lamp_calibration_pushbroom.py": "one scan per lamp",
    "test_lamp_sensing.py": "captures with a welded relay",
    "test_lamp_stage_imperfections.py": "captures with lamp and stage imperfections",
    "test_lens_distortion.py": "full-size gauge renders and fits",
    "test_mcap_viewers.py": "captures of both families read as Foxglove reads them",
    "test_monitor_foxglove.py": "a capture streamed to a websocket client",
    "test_monitor_web.py": "a real browser (chromium) on the status page",
    "test_plant_model_page.py": "chromium drawing the capture page's 3-D view",
    "test_plant_model_sim.py": "a simulated capture fused, measured and meshed",
    "test_operator_mistakes.py": "the CLI in subprocesses, captures included",
    "test_positions.py": "captures at positioner positions",
    "test_radiometry.py": "captures with dark lines and white references",
    "test_registration_camera_model.py": "snapshot captures and camera model fits",
    "test_registration_sim.py": "snapshot views registered",
    "test_registration_target.py": "chessboard views of both cameras",
    "test_reprocess.py": "captures reprocessed by worker pools and Dask",
    "test_sim_geometry.py": "full-size gauge renders",
    "test_snapshot_dark.py": "snapshot captures",
    "test_spectral_imperfections.py": "full-size pushbroom frames and the spectral calibration",
    "test_fusion_stages.py": "a simulated capture (fusion_sim.cached_capture) fused and measured",
    "test_truth_apart.py::test_processing_runs_with_the_truth_poisoned": "a simulated capture processed twice",
    # the slowest of the rest in a timed --quick run (durations at load ~14 on 2 cores)
    "test_registration_photo.py": "registers photo pairs with the Demons and intensity baselines (~45 s loaded)",
    "test_config.py::test_config_check_reports_each_missing_stage_file": "the CLI in subprocesses (~26 s loaded)",
    "test_config.py::test_config_check_command": "the CLI in subprocesses (~24 s loaded)",
    "test_sim_plants.py::test_generated_leaves_never_pass_through_each_other": "generates many plants (~24 s loaded)",
    "test_products_tools.py::test_582_band_ply_reads_in_open3d_legacy_and_tensor_and_plyfile": "20,000 points x 582 bands through Open3D in a subprocess (~18 s loaded)",
    "test_mcap_conformance.py::test_salvage_reader_reads_every_record_exactly": "all 416 conformance inputs",
    "test_mcap_conformance.py::test_inspect_and_replay_read_every_input_exactly": "all 416 conformance inputs",
    "test_mcap_conformance.py::test_recover_copies_every_input_exactly": "all 416 conformance inputs",
    "test_monitor_alerts.py::test_daemon_failed_capture_raises_an_alert": "a daemon capture that fails",
    "test_benchmarks_smoke.py::test_benchmark_smoke_form_runs": "each benchmark's smoke form (captures, "
    "fits; ~2 min together)",
    "test_calibration_orientation.py::test_without_the_travel_the_mirror_is_as_good_and_the_message_says_what_separates": (
        "two gauge fits (~17 s)"
    ),
}


# ------------------------------------------------------------------------ the real-time modules
# `bash scripts/test.sh` runs the suite in two parts: everything else on every core (pytest-xdist,
# one worker per core, a module's tests on one worker), then these modules alone, one test at a
# time. They judge what happens on the wall clock (frame rates of the vendors' SDK emulation, lines
# lost in real time, signals, page latency, a browser), which a test beside them on the other core
# would distort.
REALTIME: dict[str, str] = {
    "test_drivers_pylon.py": "pylon camera emulation at its frame rate",
    "test_drivers_realsense.py": "RealSense software devices and .bag playback in real time",
    "test_drivers_zaber_stage.py": "the stage's serial protocol on the wall clock",
    "test_emulated_stations.py": "both stations through the vendors' emulators, every line and its position",
    "test_faults_recording.py": "lines lost, killed processes and a recorder on the wall clock",
    "test_faults_soak.py": "captures with random faults in real time",
    "test_interrupts.py": "signals to the process group in every phase, within 0.5 s",
    "test_monitor_web.py": "the page under load beside a real-time capture",
    "test_monitor_foxglove.py": "Foxglove clients beside a real-time capture",
    "test_web_page_truth.py": "chromium measuring the page",
    "test_plant_model_page.py": "chromium drawing WebGL",
    "test_timeloop.py": "virtual against wall time",
    "test_daemon_clock.py": "the daemon on the wall clock",
    "test_flyscan.py": "fly scans timed on the wall clock",
    "test_station_lock.py": "a second owner refused at once",
    "test_disk_full.py": "a tmpfs filled during a real-time scan",
    "test_terminal_output.py": "the daemon's terminal while it serves",
}


# the modules that take longest (minutes of CPU in a timed full run), longest first: the parallel
# part hands modules to its workers in collection order, so starting these first keeps one
# worker from running a long module alone at the end (longest-processing-time-first)
LONGEST_FIRST: tuple[str, ...] = (
    "test_bench_traits.py",
    "test_calibration_range.py",
    "test_benchmarks_smoke.py",
    "test_reprocess.py",
    "test_lamp_calibration.py",
    "test_operator_mistakes.py",
    "test_calibration_sim.py",
    "test_lamp_calibration_pushbroom.py",
    "test_registration_target.py",
    "test_calibration_orientation.py",
    "test_color_intrinsics.py",
    "test_intrinsics_calibration.py",
)


def _module_rank(item) -> int:
    name = Path(str(item.fspath)).name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


def pytest_collection_modifyitems(config, items):  # noqa: ARG001 - pytest's hook signature
    items.sort(key=_module_rank)  # stable: every module keeps its own order
    for item in items:
        name = Path(str(item.fspath)).name
        test = getattr(item, "originalname", item.name)
        if name in SLOW or f"{name}::{test}" in SLOW:
            item.add_marker(pytest.mark.slow)
        if name in REALTIME:
            item.add_marker(pytest.mark.realtime)


@pytest.fixture(scope="module")
def browser():
    """Headless Debian chromium through chromedriver, one per test module (the page tests)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1280,900",
    ):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()
