"""Dashboard check: a finished sweep, opened as its README line says, shows its trials and scores.

    python benchmarks/dashboard_check.py [--keep] [--out DIR]

A 2-trial smoke sweep (tracked in a fresh local MLflow store) prints its dashboard line at its end;
the check serves the store with the command that line gives, opens the page it names in a real
headless Chromium (Debian's /usr/bin/chromium, driven by Playwright), and passes when:
- the page is MLflow's model-training view (its sidebar), not its GenAI view or onboarding;
- the sweep's run is listed, named with its best schedule and score;
- expanding it lists every trial of the study, each named with the score the study holds for it.
It writes a screenshot of the expanded page (``--out``). Exit 1 names the first check that fails.
``.ci/run`` runs it beside the suite.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
CHROMIUM = "/usr/bin/chromium"
SWEEP = ["maze2d", "--profile", "smoke", "--tasks", "maze2d-umaze", "--trials", "2", "--rungs", "1", "--no-ray"]


class CheckFailed(Exception):
    pass


def check(ok: bool, what: str) -> None:
    print(f"  [{'pass' if ok else 'FAIL'}] {what}", flush=True)
    if not ok:
        raise CheckFailed(what)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(args) -> None:
    root = Path(tempfile.mkdtemp(prefix="mdd-dash-"))
    env = {**os.environ, "MDD_DATA_DIR": str(root / "data"), "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlflow.db'}",
           "PYTHONWARNINGS": "ignore"}
    server = None
    try:
        print(f"1. a smoke sweep into {root}", flush=True)
        out = subprocess.run([str(BIN / "mdd-sweep"), *SWEEP, "--out", str(root / "sweep")], env=env, cwd=root,
                             capture_output=True, text=True, timeout=1200)
        check(out.returncode == 0, f"the sweep finishes (exit {out.returncode}) {out.stderr[-300:]}")
        lines = [line for line in out.stdout.splitlines() if line.startswith("dashboard: ")]
        check(len(lines) == 1, f"it prints one dashboard line: {lines}")
        match = re.fullmatch(r"dashboard: (mlflow ui .*), then open (http://\S+)", lines[0])
        check(match is not None, f"the line gives a command and a page: {lines[0]}")
        command, page = match.groups()
        check("workflowType=machine_learning" in page, f"the page asks for the model-training view: {page}")
        port = free_port()  # the line's port may be taken on a shared machine: the same command on another
        command = command.replace("--port 5000", f"--port {port}")
        page = page.replace(":5000/", f":{port}/")

        print(f"2. serve the store: {command}", flush=True)
        argv = command.split()
        if (BIN / argv[0]).is_file():  # the mlflow installed beside this Python, as an activated venv would give
            argv[0] = str(BIN / argv[0])
        server = subprocess.Popen(argv + ["--host", "127.0.0.1"], env=env, cwd=root,
                                  stdout=open(root / "server.log", "wb"), stderr=subprocess.STDOUT,
                                  start_new_session=True)
        import urllib.request

        end = time.time() + 120
        while time.time() < end:
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2).status == 200:
                    break
            except OSError:
                time.sleep(1)
        else:
            raise CheckFailed(f"the dashboard did not come up within 120 s ({root / 'server.log'})")

        import optuna

        meta = json.loads((root / "sweep" / "sweep.json").read_text())
        study = optuna.load_study(study_name=meta["study_name"], storage=meta["storage"])
        trials = [t for t in study.trials if t.state.name == "COMPLETE"]
        check(len(trials) == 2, f"the study holds 2 complete trials ({len(study.trials)} in all)")

        print(f"3. open {page} in headless Chromium", flush=True)
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-proxy-server"])
            tab = browser.new_page(viewport={"width": 1600, "height": 900})
            tab.goto(page)
            sweep_row = tab.locator("text=/sweep maze2d: best/").first
            try:
                sweep_row.wait_for(timeout=90_000)
            except Exception:  # noqa: BLE001 (named below)
                tab.screenshot(path=str(args.out / "dashboard-failed.png"))
                raise CheckFailed(f"no run named 'sweep maze2d: best ...' on {page} (screenshot in {args.out})")
            text = tab.inner_text("body")
            check("Send your first trace" not in text, "the page is not MLflow's GenAI onboarding")
            # Both views show the GenAI / Model training toggle and list the runs; the sidebar tells
            # them apart (GenAI's: Overview, Traces, Judges, Prompts...; model training's: Runs,
            # Models, Traces, Model registry).
            genai = [item for item in ("Judges", "Prompts", "Agent versions") if item in text]
            check(not genai and "Model registry" in text,
                  f"the page is MLflow's model-training view (GenAI sidebar items found: {genai or 'none'})")
            name = sweep_row.inner_text()
            best = max(trials, key=lambda t: t.value)
            check(f"{best.user_attrs['schedule']} {best.value:.1f}" in name,
                  f"the sweep's run is named with its best schedule and score: {name!r}")
            row = tab.locator(".ag-row", has=tab.locator("text=/sweep maze2d: best/")).first
            row.locator("button").first.click()  # the expander before the run's name
            for t in trials:
                shown = f"trial {t.number} {t.user_attrs['schedule']}: {t.value:.1f}"
                try:
                    tab.locator(f"text={shown}").first.wait_for(timeout=30_000)
                    ok = True
                except Exception:  # noqa: BLE001
                    ok = False
                check(ok, f"expanded, it lists '{shown} ...' (trial {t.number}'s score in the study)")
            args.out.mkdir(parents=True, exist_ok=True)
            tab.screenshot(path=str(args.out / "dashboard.png"))
            browser.close()
        print(f"dashboard check passed; screenshot {args.out / 'dashboard.png'}", flush=True)
    finally:
        if server is not None:
            try:
                os.killpg(server.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keep", action="store_true", help="keep the sweep and its store for a look")
    p.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "mdd-dashboard-check",
                   help="where the screenshots go")
    args = p.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"dashboard check FAILED: {CHROMIUM} not found (apt-get install chromium)", file=sys.stderr)
        return 1
    try:
        run(args)
    except CheckFailed as exc:
        print(f"dashboard check FAILED: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
