#!/usr/bin/env bash
# Screenshots of a run's Rerun recording, as a newcomer sees it when opening it (`rbus view DIR`).
#
#   scripts/screenshot-recording.sh RUN_DIR [OUT_PREFIX] [TIME_S]
#
# Writes OUT_PREFIX.png (the "scan" tab: 3D scene, image, confidence map, plots) and
# OUT_PREFIX-series.png (the "time series" tab), 1600 x 900, with the time cursor at TIME_S seconds of
# scan time (default: the middle of the scan). OUT_PREFIX defaults to RUN_DIR/recording. The README's
# pictures: scripts/screenshot-recording.sh runs/default docs/recording
#
# Needs no display or GPU: it runs Rerun's own viewer headless (`rerun --headless`, the viewer of the
# installed rerun-sdk) on Mesa's software Vulkan driver (lavapipe), and drives it with
# rerun.experimental.ViewerClient: open the file, set the time cursor, save a screenshot. The second
# picture opens a copy of the recording merged with the layout's time series tab active.
# One-off setup on Debian: apt-get install mesa-vulkan-drivers. Not part of CI.
set -euo pipefail
run_dir=${1:?usage: $0 RUN_DIR [OUT_PREFIX] [TIME_S]}
prefix=${2:-$run_dir/recording}
time_s=${3:-}
here=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-$here/.venv/bin/python}
exec "$python" - "$run_dir" "$prefix" "$time_s" <<'EOF'
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rerun.experimental import ViewerClient

from pipeline.recording import blueprint, merge_run, rerun_cli

PORT = 9877


def screenshot(rrd: Path, png: Path, time_s: str) -> float:
    """Open ``rrd`` in a fresh headless viewer, put the time cursor at ``time_s`` (default: mid-scan), save
    the whole window as ``png``; return the time shown (s)."""
    # In its own process group, so that it is stopped with everything it started.
    viewer = subprocess.Popen([rerun_cli(), "--headless", "--renderer",
                               "vulkan", "--window-size", "1600x900", "--port", str(PORT), "--hide-welcome-screen"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        for _ in range(100):
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{PORT}/proxy")
                client.get_state()
                break
            except Exception:
                if viewer.poll() is not None:
                    sys.exit("the headless Rerun viewer exited: is a Vulkan driver installed (mesa-vulkan-drivers)?")
                time.sleep(0.3)
        client.open(str(rrd))
        state = client.get_state()
        for _ in range(60):
            if not state.loading:
                break
            time.sleep(1)
            state = client.get_state()
        timeline = next(t for t in state.recordings[0].timelines if t.name == "time")
        t = float(time_s) if time_s else (timeline.start + timeline.end) / 2e9
        client.set_time("time", duration=t, play_state="paused")
        time.sleep(3)
        client.save_screenshot(str(png))
        return t
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait()


run_dir, prefix, time_s = Path(sys.argv[1]), Path(sys.argv[2]).resolve(), sys.argv[3]
rrd = (run_dir / "run.rrd").resolve()
if not rrd.is_file():
    sys.exit(f"{rrd} does not exist; run `rbus run --out {run_dir}` first")
t = screenshot(rrd, prefix.with_name(prefix.name + ".png"), time_s)
with tempfile.TemporaryDirectory() as tmp:
    series = merge_run(rrd.parent, Path(tmp) / "series.rrd", blueprint(active_tab=1))
    screenshot(series, prefix.with_name(prefix.name + "-series.png"), str(t))
print(f"{prefix}.png, {prefix}-series.png at time {t:.1f} s")
EOF
