"""`minions report`: the page in a real headless Chromium, overlays, PNGs, killed runs,
errors, and the ledger's per-call intervals the timeline draws."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from PIL import Image

from minions.backend import Handle, PriceSheet, Resources
from minions.billing import Ledger, read_ledger
from minions.cli import main
from minions.results.plots import PLOTS, reward_plot, timeline_plot
from minions.results.runfolder import read_run
from minions.testing.browser import Chromium, ChromiumNotFoundError, find_chromium

PLOT_NAMES = [name for name, _ in PLOTS]


def copy_run(trained_run: Path, dest: Path, run_id: str | None = None,
             scheduler: str | None = None) -> Path:
    """A copy of the fixture run, optionally as another run id and scheduler."""
    shutil.copytree(trained_run, dest)
    if run_id or scheduler:
        config = json.loads((dest / "config.json").read_text())
        summary = json.loads((dest / "summary.json").read_text())
        if run_id:
            config["run_id"] = summary["run_id"] = run_id
        if scheduler:
            config["scheduler"] = {scheduler: config["scheduler"].popitem()[1]}
            config["run"]["scheduler"] = scheduler
        (dest / "config.json").write_text(json.dumps(config))
        (dest / "summary.json").write_text(json.dumps(summary))
    return dest


def report(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, ["report", *args])
    return result.exit_code, result.stdout, result.stderr


def ink(image: Image.Image) -> tuple[float, int]:
    """Share of pixels that are not the background (the most common colour), and how
    many distinct colours there are: a drawn plot has both, a blank or broken one not."""
    rgb = image.convert("RGB")
    colours = rgb.getcolors(maxcolors=rgb.width * rgb.height) or []
    background = max(colours)[0]
    return 1.0 - background / (rgb.width * rgb.height), len(colours)


def _alive(pid: int) -> bool:
    """A process `pid` runs (a zombie waiting for its parent does not count)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


# ---------------------------------------------------------------------- the ledger
def test_ledger_records_each_call_as_an_interval_within_the_instance_life(
        trained_run: Path) -> None:
    lines = read_ledger(trained_run / "ledger.jsonl")
    assert lines
    slack = 0.01  # intervals are rounded to ms; call seconds come from another clock
    for line in lines:
        busy = line["busy"]
        assert len(busy) == line["calls"] > 0, line
        assert sum(end - start for start, end in busy) == pytest.approx(
            line["busy_seconds"], abs=slack * len(busy))
        previous_end = line["ready_at"] - slack
        for start, end in busy:
            assert previous_end - slack <= start <= end <= line["stopped_at"] + slack, line
            previous_end = end  # one call at a time, in order


def test_ledger_keeps_intervals_through_a_resume_and_loads_older_lines(tmp_path: Path) -> None:
    prices = PriceSheet("test", vcpu_second=1e-3, gb_second=1e-4)
    path = tmp_path / "ledger.jsonl"
    ledger = Ledger(prices, path)
    for iid in ("new", "old"):
        ledger.opened(Handle(iid, "run", "actor", Resources(1.0, 1.0), requested_at=100.0))
        ledger.ready(iid, at=101.0)
    ledger.busy("new", 0.25)
    ledger.busy("new", 0.5)
    ledger.closed("new")
    ledger.closed("old")
    lines = read_ledger(path)
    start, end = lines[0]["busy"][1]
    assert end - start == pytest.approx(0.5, abs=0.002)
    old = {k: v for k, v in lines[1].items() if k != "busy"}  # as an older minions wrote it
    path.write_text(json.dumps(lines[0]) + "\n" + json.dumps(old) + "\n")
    resumed = Ledger(prices, path)
    assert resumed.recover(set(), max_life_s=60.0) == []
    assert [tuple(i) for i in lines[0]["busy"]] == resumed.lives["new"].busy
    assert resumed.lives["old"].busy == []
    assert resumed.total() == pytest.approx(sum(line["cost"] for line in lines))


# ---------------------------------------------------------------------- the page
def test_report_page_renders_every_plot_in_headless_chromium(trained_run: Path,
                                                            tmp_path: Path) -> None:
    try:
        find_chromium()
    except ChromiumNotFoundError as exc:
        pytest.fail(f"the report test needs Chromium: {exc}")
    page = tmp_path / "report.html"
    code, out, err = report(str(trained_run), "--out", str(page))
    assert code == 0, err
    assert str(page) in out
    text = page.read_text()
    assert not re.search(r"<script|<link|(src|href)=\"(?!data:)", text), \
        "the page must not load anything"
    with Chromium(window=(1400, 1000)) as browser:
        load = browser.load(page.as_uri())
        assert not load.console_errors, load.console_errors
        assert not load.exceptions, load.exceptions
        assert not load.failed_requests, load.failed_requests
        assert all(u.startswith(("file:", "data:")) for u in load.requested_urls), \
            load.requested_urls
        boxes = browser.evaluate("""[...document.querySelectorAll('img.plot')].map(img => {
            const r = img.getBoundingClientRect();
            return {alt: img.alt, loaded: img.complete && img.naturalWidth > 0,
                    x: r.left + window.scrollX, y: r.top + window.scrollY,
                    width: r.width, height: r.height}; })""")
        shot = tmp_path / "report.png"
        shot.write_bytes(browser.screenshot())
        pid, home = browser.pid, browser.home
    assert pid is not None and home is not None
    assert not home.exists(), "the browser's profile must be removed"
    assert not _alive(pid), "chromium must be gone"
    assert len(boxes) == len(PLOTS), boxes
    screenshot = Image.open(shot)
    for box in boxes:
        assert box["loaded"], box
        assert box["width"] >= 600 and box["height"] >= 200, box
        region = screenshot.crop((round(box["x"]), round(box["y"]),
                                  round(box["x"] + box["width"]),
                                  round(box["y"] + box["height"])))
        share, colours = ink(region)
        assert share > 0.02 and colours > 8, (box["alt"], share, colours)


# ---------------------------------------------------------------------- overlays, PNGs
def test_two_runs_overlay_on_one_page_with_png_files(trained_run: Path, tmp_path: Path) -> None:
    fixed = copy_run(trained_run, tmp_path / "runs" / "cp")
    adapt = copy_run(trained_run, tmp_path / "runs" / "cp-adapt", run_id="cp-adapt",
                     scheduler="adapt")
    code, _, err = report(str(fixed), str(adapt))
    assert code == 2 and "--out" in err
    page, pngs = tmp_path / "compare.html", tmp_path / "plots"
    code, _, err = report(str(fixed), str(adapt), "--out", str(page), "--png", str(pngs))
    assert code == 0, err
    text = page.read_text()
    assert "cp (fixed)" in text and "cp-adapt (adapt)" in text
    assert text.count('<img class="plot"') == len(PLOTS)
    for name in PLOT_NAMES:
        with Image.open(pngs / f"{name}.png") as image:
            assert image.format == "PNG" and image.width >= 800 and image.height >= 300
    runs = [read_run(fixed), read_run(adapt)]
    for ax in reward_plot(runs).figure.axes:  # each panel has both runs' curves
        assert {"cp (fixed)", "cp-adapt (adapt)"} <= {line.get_label() for line in ax.lines}


# ---------------------------------------------------------------------- killed runs, errors
def test_a_killed_run_with_an_older_ledger_reports_what_is_there(trained_run: Path,
                                                                 tmp_path: Path) -> None:
    run = copy_run(trained_run, tmp_path / "killed")
    (run / "summary.json").unlink()
    lines = read_ledger(run / "ledger.jsonl")
    older = [{k: v for k, v in line.items() if k != "busy"} for line in lines[:-1]]
    (run / "ledger.jsonl").write_text("".join(json.dumps(line) + "\n" for line in older))
    code, _, err = report(str(run))
    assert code == 0, err
    assert "killed" in err and f"minions deploy --resume {run}" in err
    text = (run / "report.html").read_text()
    assert "No summary.json" in text and "killed, resumable" in text
    folder = read_run(run)
    assert folder.state.resumable and not folder.state.complete
    assert folder.rounds == 3 and folder.cost > 0
    timeline = timeline_plot([folder])
    labels = [t.get_text() for t in timeline.figure.legends[0].get_texts()]
    assert "up (calls not recorded)" in labels and "never closed (driver killed)" in labels


def test_a_folder_that_is_not_a_run_is_a_clear_error(tmp_path: Path) -> None:
    stuff = tmp_path / "stuff"
    stuff.mkdir()
    (stuff / "notes.txt").write_text("hello")
    code, _, err = report(str(stuff))
    assert code == 2
    assert err.startswith("error: ") and str(stuff) in err and "config.json" in err
    code, _, err = report(str(tmp_path / "missing"))
    assert code == 2 and "does not exist" in err
    (stuff / "config.json").write_text("{not json")
    code, _, err = report(str(stuff))
    assert code == 2 and "not valid JSON" in err
