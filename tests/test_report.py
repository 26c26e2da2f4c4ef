"""``rlsweep report`` end to end: a tiny grid, its files, reuse, resume, and the page as a
browser shows it (Debian's chromium, headless; .ci/run installs it)."""

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from rlsweep.cli import main
from rlsweep.seedreport.report import report_experiments, run_report

PNG = b"\x89PNG\r\n\x1a\n"
ARGS = ["--quick", "--episodes", "4", "--seeds", "2", "--eval-episodes", "2", "--quiet"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["report", *ARGS, "--out", str(out)]) == 0
    return out


@pytest.mark.xdist_group("report")  # one worker builds the module's report once
def test_report_files_and_figures(report):
    assert (report / "index.html").is_file()
    # the page's line says the budget the runs had, the quick note only what --quick adds
    html = (report / "index.html").read_text()
    assert "4 episodes x 2 seeds" in html and "quick: networks capped at 64 units" in html
    data = json.loads((report / "report.json").read_text())
    figs = data["figures"]
    assert [f["file"] for f in figs] == [
        "figures/cartpole-dqn.png",
        "figures/acrobot-dqn.png",
        "figures/cartpole-reinforce.png",
        "figures/acrobot-reinforce.png",
    ]
    expected = {
        "cartpole-dqn": ["DQN (mean) · CartPole-v1", "DQN (max) · CartPole-v1"],
        "acrobot-dqn": ["DQN (mean) · Acrobot-v1", "DQN (max) · Acrobot-v1"],
        "cartpole-reinforce": [
            "REINFORCE · CartPole-v1",
            "REINFORCE + TD(0) baseline · CartPole-v1",
        ],
        "acrobot-reinforce": ["REINFORCE · Acrobot-v1", "REINFORCE + TD(0) baseline · Acrobot-v1"],
    }
    for f in figs:
        path = report / f["file"]
        assert path.read_bytes()[:8] == PNG
        img = Image.open(path)
        assert img.size[0] >= 800 and img.size[1] >= 450
        # the panel shows exactly the two runs of the comparison
        shown = img.text["Description"].split(" | ")
        slug = path.stem
        assert [s.rsplit(" (", 1)[0] for s in shown] == expected[slug]
        pixels = np.asarray(img.convert("L"), float)
        assert pixels.std() > 5  # not blank


@pytest.mark.xdist_group("report")
def test_report_table_rows_are_finite(report):
    rows = json.loads((report / "report.json").read_text())["rows"]
    assert [r["name"] for r in rows] == [
        "cartpole-dqn-mean",
        "cartpole-dqn-max",
        "cartpole-reinforce",
        "cartpole-reinforce-td0",
        "acrobot-dqn-mean",
        "acrobot-dqn-max",
        "acrobot-reinforce",
        "acrobot-reinforce-td0",
    ]
    for r in rows:
        for key in (
            "last_mean",
            "last_std",
            "iqm",
            "regret_mean",
            "wall_time_s",
            "steps_per_s",
            "eval_mean",
        ):
            assert np.isfinite(r[key]), (r["name"], key)
        assert r["seeds"] == 2 and len(r["threshold_episodes"]) == 2
    page = (report / "index.html").read_text()
    assert page.count("<tr><td><span class='swatch'") == 8
    claims = json.loads((report / "report.json").read_text())["claims"]
    # 2 seeds: no two-run comparison can be decided, and the page says so; 4 episodes: no
    # gradient-variance checkpoint (every 50th episode), so that claim is not tested
    # (the interaction row is a parametric contrast: it has a p at 2 seeds, and no verdict)
    verdicts = {c["verdict"] for c in claims if c["kind"] != "interaction"}
    assert verdicts <= {"too few seeds (n=2)", "not tested"}, verdicts
    assert "too few seeds (n=2)" in verdicts
    assert [c["verdict"] for c in claims if c["kind"] == "interaction"] == ["inconclusive"]
    assert len(claims) == 16
    assert all(c["metric"] and c["test"] is not None for c in claims)
    family = json.loads((report / "report.json").read_text())["family"]
    assert family["decided"] == 0 and family["rows"] == 16
    page = (report / "index.html").read_text()
    assert "cannot reach p &lt; 0.05" in page
    # nothing decidable: the page says so first, the figures come before the folded rows
    assert "0 of the seed&#39;s 16 claim rows are decided at 2 seeds per run" in page
    assert page.index("Learning curves") < page.index("<details id='claims-folded'>")


@pytest.mark.xdist_group("report")
def test_rerun_reuses_finished_runs(report, capsys):
    before = {p: p.stat().st_mtime_ns for p in (report / "runs").rglob("summary.json")}
    assert len(before) == 8
    assert main(["report", *ARGS, "--out", str(report)]) == 0
    assert "reusing 8 finished run(s)" in capsys.readouterr().out
    after = {p: p.stat().st_mtime_ns for p in (report / "runs").rglob("summary.json")}
    assert after == before


@pytest.mark.slow  # about 55 s; train_together's stop-and-resume tests cover the engine side
def test_interrupted_report_resumes(tmp_path):
    exps = report_experiments(["CartPole-v1"], episodes=3, seeds=2, quick=True, eval_episodes=1)

    def stop_after_first_program():
        # True once a program's runs are saved: the report must stop between programs
        return any((tmp_path / "runs").rglob("summary.json"))

    assert (
        run_report(
            tmp_path, exps, progress=False, should_stop=stop_after_first_program, log=lambda s: None
        )
        is None
    )
    finished = sorted(
        p.parent.name
        for p in (tmp_path / "runs").rglob("summary.json")
        if json.loads(p.read_text())["complete"]
    )
    assert 0 < len(finished) < 4
    assert not (tmp_path / "index.html").exists()
    lines = []
    assert run_report(tmp_path, exps, progress=False, log=lines.append) is not None
    assert f"reusing {len(finished)} finished run(s)" in lines[0]
    assert (tmp_path / "index.html").is_file()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--allow-file-access-from-files",
]


OFFLINE = [  # the network off: every request that leaves the machine fails
    "--proxy-server=127.0.0.1:9",
    "--proxy-bypass-list=<-loopback>",
    "--host-resolver-rules=MAP * ~NOTFOUND",
]


def _browse(url: str, profile, *extra: str) -> tuple[str, list[str]]:
    """The page's DOM after its load handler, and what it wrote to the console."""
    p = subprocess.run(
        [
            CHROMIUM,
            *FLAGS,
            *OFFLINE,
            f"--user-data-dir={profile}",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=10000",
            "--enable-unsafe-swiftshader",  # WebGL in software (plotly's parcoords)
            *extra,
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    # the software WebGL of a GPU-less browser notes its own slowness ("GL Driver
    # Message ... GPU stall"): the browser's, not the page's; anything else counts
    return p.stdout, [
        s for s in p.stderr.splitlines() if ":CONSOLE" in s and "GL Driver Message" not in s
    ]


def _check_page(page, tmp_path, images: int) -> str:
    html = page.read_text()
    # nothing fetched from the network: no remote script, style sheet, image or font
    remote = re.findall(r"""(?:src|href)\s*=\s*['"]?(?:https?:)?//""", html)
    assert not remote, remote
    assert "@import" not in html and "url(http" not in html
    dom, console = _browse(page.as_uri(), tmp_path / f"{page.parent.name}-u1", "--dump-dom")
    assert not console, console  # no error, no warning, no log line
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert m, "the page's load handler did not run"
    assert m.group(1) == m.group(2) == str(images)  # every figure loaded, offline
    assert all(int(w) > 0 for w in re.findall(r'data-natural-width="(\d+)"', dom))
    shot = tmp_path / f"{page.parent.name}.png"
    _browse(
        page.as_uri(),
        tmp_path / f"{page.parent.name}-u2",
        "--window-size=1200,2400",
        f"--screenshot={shot}",
    )
    assert shot.read_bytes()[:8] == PNG
    assert np.asarray(Image.open(shot).convert("L"), float).std() > 5
    return dom


@pytest.mark.skipif(
    CHROMIUM is None,
    reason="chromium is not installed (.ci/run installs Debian's chromium package)",
)
@pytest.mark.xdist_group("report")
def test_every_page_in_headless_browser_offline(report, tmp_path):
    """Every HTML page rlsweep writes: the report, and the report with sweeps (its
    parallel-coordinates figures), opened with the network off."""
    dom = _check_page(report / "index.html", tmp_path, images=4)
    assert 'id="results"' in dom and dom.count('class="swatch"') == 8
    # the same report with a sweep: its runs are reused, only the page is new
    sweep = tmp_path / "tune"
    tune = ["tune", "--algo", "reinforce", "--trials", "3", "--batch", "3", "--seeds", "1"]
    assert main([*tune, "--episodes", "3", "--out", str(sweep), "--quiet"]) == 0
    with_sweeps = tmp_path / "with-sweeps"
    shutil.copytree(report / "runs", with_sweeps / "runs")
    args = [*ARGS, "--out", str(with_sweeps), "--with-sweeps", str(sweep)]
    assert main(["report", *args]) == 0
    dom = _check_page(with_sweeps / "index.html", tmp_path, images=5)
    assert "Hyperparameter sweeps" in dom
    # tune's interactive parallel coordinates (Optuna's plotly figure, plotly.js inline)
    page = sweep / "parallel_coordinates.html"
    dom, console = _browse(page.as_uri(), tmp_path / "pc", "--dump-dom")
    assert not console, console
    titles = re.findall(r'class="axis-title"[^>]*>([^<]+)<', dom)
    assert sorted(titles) == ["hidden_dim", "lr_policy", "regret"], titles
