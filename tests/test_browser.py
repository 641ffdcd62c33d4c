"""The dashboard in a real browser: `streamlit run app.py` on a free port, driven by headless Chromium.

Visits every page (saving screenshots into a temporary folder, or into $CTXCTRL_SCREENSHOTS: `make
screenshots` points it at docs/screenshots), runs a closed-loop comparison, checks a Plotly chart rendered
and the CSV download holds the trajectories, that names and colours agree between pages, that inputs and
results survive navigation, that a run stopped before its first validation becomes selectable, that the
monitor follows a new launch, runs two browser sessions at the same time to check each gets its own
results, and types a disturbance into the Closed loop page's data editor (a glide-data-grid canvas: real
clicks and key presses) to check it reaches the run's CSV and that a bad row stops the run. Needs Debian's
chromium and chromedriver (`make test` installs them).
"""

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[1]
SHOTS = Path(os.environ.get("CTXCTRL_SCREENSHOTS") or tempfile.mkdtemp(prefix="ctxctrl-screenshots-"))
CHROMIUM, CHROMEDRIVER = (
    shutil.which("chromium") or "/usr/bin/chromium",
    shutil.which("chromedriver") or "/usr/bin/chromedriver",
)
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--window-size=1400,1800",
]
# The page a session opens on, and what it shows when it is ready.
PAGES = {
    "overview": ("", "one controller for a whole class"),
    "plants": ("plants", "Plants"),
    "closed_loop": ("closed_loop", "Closed loop"),
    "benchmark": ("benchmark", "Benchmark"),
    "training": ("training", "Training"),
}

if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
    pytest.skip(
        f"the browser test needs Debian's chromium and chromedriver ({CHROMIUM}, {CHROMEDRIVER} absent): "
        "apt-get install -y chromium chromium-driver",
        allow_module_level=True,
    )
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install -e '.[test]')")
from selenium.common.exceptions import (  # noqa: E402
    ElementNotInteractableException,
    NoSuchElementException,
    StaleElementReferenceException,
    TimeoutException,
)
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402
from ctxctrl.plants.evaporator import EVAPORATOR  # noqa: E402

SERVER_RUNS = {}  # the test server's runs folder
TIMEOUT = float(os.environ.get("CTXCTRL_BROWSER_TIMEOUT", 120))  # [s] for a page or a run to show up (2 shared cores)
# Training settings that finish in seconds whatever the initial checkpoint (the architecture stays the paper's).
TINY_TRAINING = ["episode_length=20", "val_size=2", "val_every=1", "checkpoint_every=1", "warmup_iters=0"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """`streamlit run app.py` on a free localhost port, its runs folder in a temporary directory."""
    port = free_port()
    runs = tmp_path_factory.mktemp("runs")
    SERVER_RUNS["dir"] = runs
    log = open(tmp_path_factory.mktemp("log") / "streamlit.log", "w")
    env = dict(os.environ, CTXCTRL_RUNS=str(runs), CTXCTRL_QUIET="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "streamlit",
            "run",
            "app.py",
            "--server.headless",
            "true",
            "--server.port",
            str(port),
            "--server.address",
            "127.0.0.1",
            "--server.fileWatcherType",
            "none",
            "--browser.gatherUsageStats",
            "false",
            "--client.toolbarMode",
            "viewer",
        ],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if urllib.request.urlopen(f"{url}/_stcore/health", timeout=2).read() == b"ok":
                break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"streamlit did not start (see {log.name})")
        time.sleep(0.5)
    # A server's very first script run takes the legacy pages/ path, which does not know the deep links
    # (a "Page not found" dialog over the right page); open "/" once so the tests start from a warm server.
    warm = make_driver(tmp_path_factory.mktemp("warm"))
    try:
        warm.get(url)
        wait(warm, idle, what="the first page of the server")
    finally:
        warm.quit()
    yield url
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


def make_driver(download_dir: Path):
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_experimental_option(
        "prefs",
        {
            "download.default_directory": str(download_dir),
            "download.prompt_for_download": False,
            "safebrowsing.enabled": False,
        },
    )
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path=CHROMEDRIVER), options=options)
    driver.execute_cdp_cmd("Page.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(download_dir)})
    return driver


@pytest.fixture
def browser(tmp_path):
    driver = make_driver(tmp_path)
    driver.download_dir = tmp_path
    yield driver
    driver.quit()


def wait(driver, condition, timeout=TIMEOUT, what="the page"):
    return WebDriverWait(
        driver,
        timeout,
        poll_frequency=0.25,
        ignored_exceptions=(NoSuchElementException, StaleElementReferenceException, ElementNotInteractableException),
    ).until(lambda d: condition(d), message=f"timed out waiting for {what}")


def idle(driver):
    """True once the app is not running a script (no 'Running…' status widget) and has rendered."""
    running = driver.find_elements(By.CSS_SELECTOR, '[data-testid="stStatusWidget"] *')
    return not any("Running" in (e.text or "") for e in running) and driver.find_elements(
        By.CSS_SELECTOR, '[data-testid="stMain"] h1'
    )


def settled(quiet_s=0.75):
    """A condition: the app is idle and has stayed idle for ``quiet_s`` (a rerun that starts a little after the
    action that caused it is waited for, however slow the machine; no fixed sleep)."""
    since = [None]

    def check(driver):
        if not idle(driver):
            since[0] = None
            return False
        since[0] = since[0] or time.monotonic()
        return time.monotonic() - since[0] >= quiet_s

    return check


def charts_drawn(driver, n=1):
    """At least ``n`` Plotly charts whose every trace has as many x as y values and whose SVG is drawn."""
    return driver.execute_script(
        """
        const charts = document.querySelectorAll('.js-plotly-plot');
        if (charts.length < arguments[0]) return false;
        for (const c of charts) {
            // _fullData: the traces as Plotly drew them (x and y decoded from their base64 typed arrays)
            if (!c._fullData || !c.querySelector('.main-svg')) return false;
            for (const t of c._fullData) if (t.x && t.y && t.x.length !== t.y.length) return false;
        }
        return true;""",
        n,
    )


def dismiss_page_not_found(driver):
    """Close Streamlit's "Page not found" dialog, which a browser's first deep link into a fresh session shows
    over the right page (the navigation's pages are known only once the app has run once); True when none is
    left."""
    dialogs = [
        e
        for e in driver.find_elements(By.CSS_SELECTOR, '[data-testid="stDialog"]')
        if "Page not found" in (e.text or "")
    ]
    for dialog in dialogs:
        close = dialog.find_elements(By.CSS_SELECTOR, 'button[aria-label="Close"]')
        if close:
            close[0].click()
        else:
            ActionChains(driver).send_keys(Keys.ESCAPE).perform()
    return not dialogs


def open_page(driver, url, page):
    path, text = PAGES[page]
    driver.get(f"{url}/{path}")
    wait(driver, lambda d: any(text in h.text for h in d.find_elements(By.CSS_SELECTOR, "h1")), what=page)
    wait(driver, idle, what=f"{page} to finish rendering")
    wait(driver, dismiss_page_not_found, what="the 'Page not found' dialog to close")
    assert_no_exception(driver)


def assert_no_exception(driver):
    errors = driver.find_elements(By.CSS_SELECTOR, '[data-testid="stException"]')
    assert not errors, errors[0].text


def button(driver, label):
    return wait(
        driver,
        lambda d: next(
            (b for b in d.find_elements(By.TAG_NAME, "button") if b.text.strip().endswith(label) and b.is_enabled()),
            None,
        ),
        what=f"button {label!r}",
    )


def click(driver, element):
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", element)
    driver.execute_script("arguments[0].click();", element)


def type_into(driver, label, value, tag="input", commit=True):
    """Replace the text of the input (or textarea) with this aria-label; ``commit`` presses Enter and waits."""

    def replace(d):  # found afresh on every try: a rerun may replace or grey the element meanwhile
        box = d.find_element(By.CSS_SELECTOR, f'{tag}[aria-label="{label}"]')
        d.execute_script("arguments[0].scrollIntoView({block: 'center'});", box)
        box.send_keys(Keys.CONTROL, "a")
        box.send_keys(Keys.DELETE)
        box.send_keys(str(value))
        return box.get_attribute("value") == str(value)  # under load a keystroke can be lost: try again

    wait(driver, replace, what=f"{tag} {label!r} to take the text")
    if not commit and tag == "input":  # leave the field so the widget commits its value before a submit
        driver.find_element(By.CSS_SELECTOR, f'{tag}[aria-label="{label}"]').send_keys(Keys.TAB)
        wait(driver, settled(0.3), what=f"{label!r} to commit")
    if commit:
        driver.find_element(By.CSS_SELECTOR, f'{tag}[aria-label="{label}"]').send_keys(Keys.ENTER)
        wait(driver, settled(), what="the rerun")


def set_number(driver, label, value):
    type_into(driver, label, value)


def choose_radio(driver, text):
    label = wait(
        driver,
        lambda d: next(
            (e for e in d.find_elements(By.CSS_SELECTOR, '[role="radiogroup"] label') if e.text.strip() == text), None
        ),
        what=f"radio {text!r}",
    )
    click(driver, label)
    wait(
        driver,
        lambda d: (
            next((e for e in d.find_elements(By.CSS_SELECTOR, '[role="radiogroup"] label') if e.text.strip() == text))
            .find_element(By.TAG_NAME, "input")
            .is_selected()
        ),
        what=f"radio {text!r} to be chosen",
    )
    wait(driver, settled(), what="the rerun")


def plotly_charts(driver):
    return driver.find_elements(By.CSS_SELECTOR, ".js-plotly-plot")


def shot(driver, name, scroll_to=None):
    """Save <SHOTS>/<name>.png, scrolled to the element holding ``scroll_to`` text if given."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    if scroll_to:
        target = driver.find_elements(By.XPATH, f"//*[contains(text(), {scroll_to!r})]")
        if target:
            driver.execute_script("arguments[0].scrollIntoView({block: 'start'});", target[0])
    if plotly_charts(driver):
        wait(driver, charts_drawn, what="Plotly to finish drawing")
    driver.save_screenshot(str(SHOTS / f"{name}.png"))


def download_csv(driver, label, timeout=30):
    before = set(driver.download_dir.glob("*.csv"))
    click(driver, button(driver, label))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        new = [p for p in set(driver.download_dir.glob("*.csv")) - before if p.stat().st_size > 0]
        if new and not list(driver.download_dir.glob("*.crdownload")):
            return pd.read_csv(new[0], comment="#")  # it starts with its scenario as "# key: value" lines
        time.sleep(0.25)
    raise AssertionError(f"no CSV downloaded for {label!r}")


def add_option(driver, label, option):
    """Pick ``option`` in the multiselect with this aria-label (type it, then Enter)."""

    def picked(d):
        # a chip: baseweb tags, or (newer Streamlit) spans with data-tag
        return any(option in chip.text for chip in d.find_elements(By.CSS_SELECTOR, '[data-baseweb="tag"], [data-tag]'))

    def pick(d):  # found afresh on every try, as in type_into
        if picked(d):  # an earlier try's pick that the page showed only after that try looked
            return True
        box = d.find_element(By.CSS_SELECTOR, f'input[aria-label^="{label}"]')
        d.execute_script("arguments[0].scrollIntoView({block: 'center'});", box)
        box.click()
        if box.get_attribute("value"):  # a try that timed out left its text in the box: start from empty
            box.send_keys(Keys.CONTROL, "a")  # (never Backspace on an empty box: it removes the last chip)
            box.send_keys(Keys.DELETE)
        box.send_keys(option)
        WebDriverWait(d, 20).until(lambda dd: dd.find_elements(By.CSS_SELECTOR, '[role="option"]'))
        box.send_keys(Keys.ENTER)
        box.send_keys(Keys.ESCAPE)
        return picked(d)

    wait(driver, pick, timeout=90, what=f"{option!r} to be picked")


def run_comparison(driver, url, seed, nmpc_horizon=None):
    """On Closed loop: the sidebar seed, 4 plants (the default) sampled at ± 5 %, the default controllers
    (and the oracle NMPC at ``nmpc_horizon``); returns the downloaded CSV."""
    open_page(driver, url, "closed_loop")
    set_number(driver, "seed", seed)
    choose_radio(driver, "sampled at a chosen perturbation")
    if nmpc_horizon:
        add_option(driver, "controllers to compare", "NMPC oracle")
        type_into(driver, "NMPC horizon N [samples] (1-30)", nmpc_horizon, commit=False)
    click(driver, button(driver, "Run comparison"))
    wait(
        driver,
        lambda d: (
            len(plotly_charts(d)) >= 2 and d.find_elements(By.XPATH, "//*[contains(text(), '3 · Results')]") and idle(d)
        ),
        what="the comparison's results",
    )
    assert_no_exception(driver)
    return download_csv(driver, "All trajectories (CSV)")


def expected_pid_frame(seed):
    from ctxctrl import sample_plants, step_reference
    from ctxctrl.evaluation import comparison

    ref = step_reference([(0, 25.0), (20, 21.0), (60, 23.5)], length=100, plant=EVAPORATOR)
    result = comparison.compare(["pid"], sample_plants(4, 0.05, seed=seed, plant=EVAPORATOR), ref, seed=seed, workers=1)
    return result.trajectories["PID"].to_frame()


def test_every_page_renders_and_a_comparison_downloads_its_trajectories(server, browser):
    for page in ("overview",):
        open_page(browser, server, page)
        wait(
            browser,
            lambda d: d.find_elements(By.CSS_SELECTOR, '[data-testid="stSidebar"] input[aria-label="seed"]'),
            what="the shared sidebar",
        )
        shot(browser, page)

    open_page(browser, server, "plants")
    click(browser, button(browser, "Sample plants"))
    wait(browser, lambda d: plotly_charts(d) and idle(d), what="the open-loop chart")
    assert_no_exception(browser)
    shot(browser, "plants")

    open_page(browser, server, "closed_loop")
    wait(browser, charts_drawn, what="the r / y_d preview with its data")  # issue 27 items 2 and 9
    preview = traces(browser, 0)
    assert browser.execute_script("return document.querySelector('.js-plotly-plot')._fullData[0].x.length") == 100
    assert preview["r"] != preview["y_d (reference model)"]  # r and y_d in two colours
    click(browser, button(browser, "Run comparison"))
    wait(browser, lambda d: len(plotly_charts(d)) >= 2 and idle(d), what="the comparison")
    assert_no_exception(browser)
    closed_loop_colours = traces(browser, 1)
    shot(browser, "closed_loop", scroll_to="2 · Plants")
    frame = download_csv(browser, "All trajectories (CSV)")
    assert {"controller", "episode", "time [s]", "r [%]", "y_d [%]", "X2 [%]", "P100 [kPa]", "F200 [kg/min]"} <= set(
        frame.columns
    )
    assert "PID" in set(frame["controller"]) and len(frame) == 100 * frame["controller"].nunique()
    assert frame["X2 [%]"].notna().all()

    open_page(browser, server, "benchmark")
    click(browser, button(browser, "Run benchmark"))
    wait(browser, lambda d: plotly_charts(d) and idle(d), what="the benchmark")
    assert_no_exception(browser)
    boxes = traces(browser, 0)
    shared = set(boxes) & set(closed_loop_colours)
    assert {"PID", "contextual"} <= shared  # one name per controller on both pages …
    assert all(boxes[n] == closed_loop_colours[n] for n in shared)  # … and one colour
    assert len({boxes[n] for n in shared}) == len(shared)
    shot(browser, "benchmark")


def traces(driver, index):
    """Name -> colour of the traces of the index-th Plotly chart on the page, as the browser drew them."""
    return driver.execute_script(
        """
        const out = {};
        for (const t of document.querySelectorAll('.js-plotly-plot')[arguments[0]].data) {
            const c = (t.line && t.line.color) || (t.marker && t.marker.color);
            if (t.name && c && !(t.name in out)) out[t.name] = c;
        }
        return out;""",
        index,
    )


def selectbox_text(driver, label):
    """What the selectbox with this label shows (its text, or its input's value)."""
    return driver.execute_script(
        """
        for (const box of document.querySelectorAll('[data-testid="stSelectbox"]')) {
            const l = box.querySelector('label');
            if (!l || l.innerText.trim() !== arguments[0]) continue;
            const input = box.querySelector('input');
            return box.innerText + ' ' + (input ? input.value : '');
        }
        return '';""",
        label,
    )


def nav(driver, title):
    """Go to a page through the sidebar's menu (the same session, unlike a new URL)."""
    link = wait(
        driver,
        lambda d: next(
            (
                a
                for a in d.find_elements(By.CSS_SELECTOR, '[data-testid="stSidebarNav"] a')
                if a.text.strip().endswith(title)
            ),
            None,
        ),
        what=f"the menu entry {title!r}",
    )
    click(driver, link)
    wait(driver, lambda d: any(title in h.text for h in d.find_elements(By.CSS_SELECTOR, "h1")), what=title)
    wait(driver, idle, what=f"{title} to finish rendering")
    assert_no_exception(driver)


def test_inputs_and_results_survive_navigation(server, browser):
    from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS

    label = "number of plants ({}-{})".format(*CLOSED_LOOP_LIMITS["n"])  # the Plants page's limit is the library's
    open_page(browser, server, "plants")
    type_into(browser, label, 3, commit=False)
    click(browser, button(browser, "Sample plants"))
    wait(browser, lambda d: plotly_charts(d) and idle(d), what="the open-loop chart")
    nav(browser, "Closed loop")
    nav(browser, "Training")
    time.sleep(12)  # deliberately past the monitor's 10-s refresh, which used to reset every other page's inputs
    wait(browser, settled(), what="the Training page")
    nav(browser, "Plants")
    box = browser.find_element(By.CSS_SELECTOR, f'input[aria-label="{label}"]')
    assert box.get_attribute("value") == "3"
    assert "3 plants at ± 5 %, seed 0" in browser.execute_script(
        "return document.querySelector('.js-plotly-plot').layout.title.text"
    )  # the results stayed too
    stale = [e.text for e in browser.find_elements(By.CSS_SELECTOR, '[data-testid="stAlert"]') if "stale" in e.text]
    assert not stale, stale


def test_a_run_stopped_before_its_first_validation_is_selectable_and_the_monitor_follows_a_new_launch(server, browser):
    from ctxctrl.training import jobs as training_jobs

    launch_training(
        browser,
        server,
        "early-stop",
        10000,
        [t for t in TINY_TRAINING if not t.startswith("val_every")] + ["val_every=5000"],
    )
    wait(
        browser,
        lambda d: any(v.endswith(" of 10000") for v in metric_values(d)),
        timeout=180,
        what="the first iteration, shown with the planned total",
    )
    click(browser, button(browser, "Stop (save and exit)"))
    wait(browser, lambda d: "stopped" in metric_values(d), timeout=120, what="the run to stop")
    wait(
        browser,
        lambda d: d.find_elements(
            By.XPATH, "//p[contains(., 'never validated') and contains(., 'selectable in the sidebar')]"
        ),
        what="what was saved",
    )
    labels = [c.label for c in training_jobs.list_checkpoints(runs_root=SERVER_RUNS["dir"])]
    assert "run: early-stop (stopped, not validated)" in labels
    # a launch elsewhere (another tab, a script): the monitor switches to it by itself, no click
    other = training_jobs.launch(
        "elsewhere", root=SERVER_RUNS["dir"], command=[sys.executable, "-c", "import time; time.sleep(60)"]
    )
    try:
        wait(
            browser,
            lambda d: "elsewhere (running)" in selectbox_text(d, "run"),
            timeout=60,
            what="the monitor to follow the new run",
        )
    finally:
        training_jobs.stop(other.name, root=SERVER_RUNS["dir"], kill=True)


def metric_values(driver):
    return [e.text for e in driver.find_elements(By.CSS_SELECTOR, '[data-testid="stMetricValue"]')]


def launch_training(driver, url, name, iters, settings):
    """Fill the Training page's form (batch size 2) and launch; wait for the launch message."""
    open_page(driver, url, "training")
    type_into(driver, "run name (a folder under runs/; an existing run resumes)", name, commit=False)
    type_into(driver, "iterations (1-100000)", iters, commit=False)
    type_into(driver, "batch size [episodes] (1-4096)", 2, commit=False)
    type_into(
        driver,
        "more settings, one key=value a line (e.g. model.n_layer=4, val_size=32)",
        "\n".join(settings),
        tag="textarea",
        commit=False,
    )
    click(driver, button(driver, "Launch training"))
    wait(driver, lambda d: d.find_elements(By.XPATH, "//*[contains(text(), 'Launched run')]"), what="the launch")


def test_training_runs_in_the_background_and_its_curves_update_live(server, browser):
    launch_training(browser, server, "browser-run", 3, TINY_TRAINING)
    assert_no_exception(browser)
    # no reload, no click: the fragment re-reads the log until the run is done
    wait(browser, lambda d: "done" in metric_values(d), timeout=180, what="the run to finish")
    wait(browser, lambda d: plotly_charts(d) and idle(d), what="the training curves")
    assert_no_exception(browser)
    browser.refresh()  # the state is on disk: a reload shows the same run and its checkpoint in the sidebar
    wait(browser, lambda d: "done" in metric_values(d) and plotly_charts(d), what="the run after a reload")
    assert browser.find_elements(By.XPATH, "//p[contains(., 'is selectable in the sidebar')]")
    from ctxctrl.training import jobs as training_jobs  # the list the sidebar shows

    assert "run: browser-run (done)" in [c.label for c in training_jobs.list_checkpoints(runs_root=SERVER_RUNS["dir"])]
    shot(browser, "training")


def test_two_sessions_running_at_the_same_time_get_their_own_results(server, tmp_path):
    import threading

    drivers = [make_driver(tmp_path / "a"), make_driver(tmp_path / "b")]
    for d, sub in zip(drivers, ("a", "b")):
        d.download_dir = tmp_path / sub
        d.download_dir.mkdir()
    frames, failures = {}, []

    def go(driver, seed):
        try:  # one session also runs an NMPC: the sessions share the server's solver, one at a time
            frames[seed] = run_comparison(driver, server, seed, nmpc_horizon=3 if seed == 11 else None)
        except Exception as exc:  # reported below, with the other session's outcome
            failures.append(f"seed {seed}: {type(exc).__name__}: {exc}")

    try:
        threads = [threading.Thread(target=go, args=(d, s)) for d, s in zip(drivers, (11, 22))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        for d in drivers:
            d.quit()
    assert not failures, failures
    for seed in (11, 22):
        got, want = frames[seed], expected_pid_frame(seed)
        pid = got[got["controller"] == "PID"].reset_index(drop=True)
        assert len(pid) == len(want) == 400
        np.testing.assert_allclose(pid["X2 [%]"], want["X2 [%]"], rtol=1e-9)
    assert "NMPC oracle N=3" in set(frames[11]["controller"]) and "NMPC oracle N=3" not in set(frames[22]["controller"])
    pid = [f[f["controller"] == "PID"]["X2 [%]"].to_numpy() for f in (frames[11], frames[22])]
    assert not np.allclose(*pid)


# The disturbance editor (Closed loop page) is a glide-data-grid: cells are drawn on a canvas, with an
# accessible <table> beside it (td id "glide-cell-<column from 1>-<row from 0>", its text the cell's value)
# and, while a cell is edited, an overlay <input> in #portal (a text box, or a selectbox column's search).
ROW_PX = 35  # [px] Streamlit's height of the editor's header and of each row
FIRST_COLUMN_X = 100  # [px] from the grid's left edge: inside the first column, right of the row markers


def disturbance_editor(driver):
    return driver.find_element(
        By.XPATH,
        "//*[@data-testid='stExpander'][.//summary[contains(., 'Unmeasured "
        "disturbances')]]//*[@data-testid='stDataFrame']",
    )


def grid_cell(editor, column, row):
    return editor.find_element(By.CSS_SELECTOR, f'td[id="glide-cell-{column + 1}-{row}"]')


def overlay_input(driver):
    return driver.find_element(By.CSS_SELECTOR, "#portal input")


def edit_cell(driver, column, row, text):
    """Type ``text`` into a cell of the disturbance editor as a user does and wait for the rerun: click the
    row's first cell, arrow to the column, Enter opens the cell's editor, type, Enter commits (in a
    selectbox column Enter takes the first option matching the typed text); the cell then shows ``text``."""

    def selected(d):  # the selected column of the row, or None
        return next(
            (c for c in range(5) if grid_cell(disturbance_editor(d), c, row).get_attribute("aria-selected") == "true"),
            None,
        )

    def select(d):  # tried again until the cell is selected: under load a click or a key can be lost
        at = selected(d)
        if at == column:
            return True
        if d.find_elements(By.CSS_SELECTOR, "#portal input"):  # an editor left open: close it
            ActionChains(d).send_keys(Keys.ESCAPE).perform()
            return False
        if at is None:  # (a click on a selected cell would open its editor)
            grid = disturbance_editor(d).find_element(By.CSS_SELECTOR, '[data-testid="stDataFrameResizable"]')
            d.execute_script("arguments[0].scrollIntoView({block: 'center'});", grid)
            ActionChains(d).move_to_element_with_offset(
                grid, FIRST_COLUMN_X - grid.rect["width"] / 2, ROW_PX * (row + 1.5) - grid.rect["height"] / 2
            ).click().perform()
            at = selected(d)
            if at is None:
                return False
        ActionChains(d).send_keys(*[Keys.ARROW_RIGHT if column > at else Keys.ARROW_LEFT] * abs(column - at)).perform()
        return selected(d) == column

    def type_text(d):
        if not d.find_elements(By.CSS_SELECTOR, "#portal input"):
            ActionChains(d).send_keys(Keys.ENTER).perform()  # open the selected cell's editor
        try:
            box = WebDriverWait(d, 5).until(overlay_input)
        except TimeoutException:
            return False
        box.send_keys(Keys.CONTROL, "a")
        box.send_keys(str(text))  # replaces what the cell held
        return box.get_attribute("value") == str(text)

    wait(driver, select, timeout=60, what=f"the disturbance editor's cell ({column}, {row}) to be selected")
    wait(driver, type_text, timeout=60, what=f"the cell's editor to take {text!r}")
    overlay_input(driver).send_keys(Keys.ENTER)
    want = str(text)
    try:
        wait(
            driver,
            lambda d: (
                not d.find_elements(By.CSS_SELECTOR, "#portal input")
                and grid_cell(disturbance_editor(d), column, row).get_attribute("textContent") == want
            ),
            timeout=30,
            what=f"the cell ({column}, {row}) to show {want!r}",
        )
    except TimeoutException:
        raise AssertionError(
            f"the cell ({column}, {row}) shows "
            f"{grid_cell(disturbance_editor(driver), column, row).get_attribute('textContent')!r}, "
            f"not {want!r}"
        ) from None
    wait(driver, settled(), what="the rerun after the edit")


def alerts(driver):
    return [e.text for e in driver.find_elements(By.CSS_SELECTOR, '[data-testid="stAlert"]')]


def run_button(driver):
    return next(b for b in driver.find_elements(By.TAG_NAME, "button") if b.text.strip().endswith("Run comparison"))


def refused(driver, *words):
    """True when the page shows its disturbance error with all these words and the Run button is disabled."""
    return (
        any("Fix the disturbances" in a and all(w in a for w in words) for a in alerts(driver))
        and not run_button(driver).is_enabled()
    )


def test_a_disturbance_typed_into_the_editor_reaches_the_csv_and_a_bad_row_stops_the_run(server, browser):
    open_page(browser, server, "closed_loop")
    click(
        browser,
        wait(
            browser,
            lambda d: d.find_element(
                By.XPATH, "//*[@data-testid='stExpander']//summary[contains(., 'Unmeasured disturbances')]"
            ),
            what="the disturbances' expander",
        ),
    )
    editor = wait(
        browser, lambda d: disturbance_editor(d).is_displayed() and disturbance_editor(d), what="the disturbance editor"
    )
    assert not editor.find_elements(By.CSS_SELECTOR, "td")  # no rows yet
    click(browser, editor.find_element(By.CSS_SELECTOR, 'button[aria-label="Add row"]'))
    wait(browser, lambda d: len(disturbance_editor(d).find_elements(By.CSS_SELECTOR, "td")) == 5, what="the new row")
    wait(browser, settled(), what="the rerun after adding the row")
    for column, text in enumerate(["30", "F1", "0.2", "relative", "0"]):  # time, constant, change, kind, ramp
        edit_cell(browser, column, 0, text)
    wait(
        browser,
        lambda d: not any("Fix the disturbances" in a for a in alerts(d)) and run_button(d).is_enabled(),
        what="a valid disturbance table",
    )

    # the default controllers (contextual and PID) on the nominal plant
    click(browser, button(browser, "Run comparison"))
    wait(
        browser,
        lambda d: (
            any("3 · Results" in h.text and "1 disturbance" in h.text for h in d.find_elements(By.CSS_SELECTOR, "h3"))
            and len(plotly_charts(d)) >= 2
            and idle(d)
        ),
        what="the comparison's results with the disturbance",
    )
    assert_no_exception(browser)
    frame = download_csv(browser, "All trajectories (CSV)")
    assert "F1 [kg/min]" in frame.columns, list(frame.columns)  # the disturbed constant, over time
    assert set(frame["controller"]) == {"PID", "contextual"}
    from ctxctrl import plants

    evaporator = plants.get("evaporator")
    nominal = evaporator.nominal[evaporator.constant_names.index("F1")]
    assert nominal == pytest.approx(10.0)
    for name, traj in frame.groupby("controller"):
        t, f1 = traj["time [s]"].to_numpy(), traj["F1 [kg/min]"].to_numpy()
        assert len(t) == 100
        np.testing.assert_allclose(f1[t < 30], nominal, err_msg=name)  # the nominal F1 until 30 s ...
        np.testing.assert_allclose(f1[t >= 30], 1.2 * nominal, err_msg=name)  # ... then +20 % (ramp 0: a step)

    # a relative change of -150 % drives F1 to <= 0 (shown as ≤): the page names the row and nothing can run
    edit_cell(browser, 2, 0, "-1.5")
    wait(browser, lambda d: refused(d, "row 1", "drives F1 to"), what="the error for the bad change")
    # a time beyond the 100 s episode (the change fixed again)
    edit_cell(browser, 2, 0, "0.2")
    edit_cell(browser, 0, 0, "500")
    wait(browser, lambda d: refused(d, "row 1", "outside the episode"), what="the error for the bad time")
    browser.execute_script("arguments[0].scrollIntoView({block: 'center'});", run_button(browser))
    ActionChains(browser).move_to_element(run_button(browser)).click().perform()  # a disabled button does nothing
    wait(browser, settled(), what="the page after the click")
    # nothing ran: the results shown are still the first run's, marked stale against the bad table
    stale_notes = [a for a in alerts(browser) if "stale" in a]
    assert any("disturbances was" in a for a in stale_notes), stale_notes
    assert not any("reference was" in a for a in stale_notes), stale_notes  # only the table changed
    assert any(
        "3 · Results" in h.text and "1 disturbance" in h.text for h in browser.find_elements(By.CSS_SELECTOR, "h3")
    )
    assert_no_exception(browser)


def slider_value(driver, label):
    """The value of the slider with this label (its range input's)."""
    return driver.find_element(By.CSS_SELECTOR, f'input[type="range"][aria-label="{label}"]').get_attribute("value")


def move_slider(driver, label, presses):
    """Press the right arrow ``presses`` times on the slider with this label (one step each)."""
    thumb = wait(
        driver, lambda d: d.find_element(By.CSS_SELECTOR, f'input[type="range"][aria-label="{label}"]'), what=label
    )
    before = float(slider_value(driver, label))
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'}); arguments[0].focus();", thumb)
    thumb.send_keys(*[Keys.ARROW_RIGHT] * presses)
    wait(driver, lambda d: float(slider_value(d, label)) > before, what=f"slider {label!r} to move")
    wait(driver, settled(), what="the rerun after the slider")


def test_closed_loop_inputs_survive_a_long_visit_to_training_and_a_class_switch(server, browser):
    """Issue 35 item 1: the Closed loop form's perturbation level and number of plants, and the Plants page's
    number of plants, survive 25 s on Training (past its 10-s idle refresh, a fragment rerun) and a switch to
    another class and back."""
    from ctxctrl import plants
    from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS

    level, n_plants = "perturbation level [± %]", "number of plants ({}-{})".format(*CLOSED_LOOP_LIMITS["n"])
    open_page(browser, server, "plants")
    type_into(browser, n_plants, 5)
    nav(browser, "Closed loop")
    choose_radio(browser, "sampled at a chosen perturbation")
    move_slider(browser, level, 4)
    chosen = slider_value(browser, level)
    type_into(browser, n_plants, 3, commit=False)
    click(browser, button(browser, "Run comparison"))
    wait(browser, lambda d: len(plotly_charts(d)) >= 2 and idle(d), timeout=3 * TIMEOUT, what="the comparison")
    assert_no_exception(browser)
    nav(browser, "Training")
    time.sleep(25)  # longer than any of the Training page's refreshes (its idle monitor reruns every 10 s)
    wait(browser, settled(), what="the Training page")
    other = next(name for name in plants.names() if name != plants.DEFAULT)
    for title in (other, plants.DEFAULT):  # another class and back, by the name the selector shows

        def pick(d, title=title):  # a real click opens the list (a script's click does not); tried until it does
            box = d.find_element(By.CSS_SELECTOR, '[data-testid="stSidebar"] [data-testid="stSelectbox"] input')
            d.execute_script("arguments[0].scrollIntoView({block: 'center'});", box)
            box.click()
            option = next((o for o in d.find_elements(By.CSS_SELECTOR, '[role="option"]') if o.text == title), None)
            if option is not None:
                option.click()
            return option is not None

        wait(browser, pick, what=f"the class {title!r} to be picked")
        wait(browser, lambda d: title in selectbox_text(d, "plant class"), what=f"the class {title!r} chosen")
        wait(browser, settled(), what="the class switch")
    nav(browser, "Closed loop")
    assert slider_value(browser, level) == chosen
    box = browser.find_element(By.CSS_SELECTOR, f'input[aria-label="{n_plants}"]')
    assert box.get_attribute("value") == "3"
    stale = [a for a in alerts(browser) if "stale" in a]
    assert not stale, stale
    nav(browser, "Plants")
    assert browser.find_element(By.CSS_SELECTOR, f'input[aria-label="{n_plants}"]').get_attribute("value") == "5"


def test_unsubmitted_form_edits_survive_a_change_outside_the_form(server, browser):
    """Issue 35: changing the episode length (outside the Closed loop form) threw away the form's unsubmitted
    number of plants."""
    from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS

    n_plants = "number of plants ({}-{})".format(*CLOSED_LOOP_LIMITS["n"])
    open_page(browser, server, "closed_loop")
    choose_radio(browser, "sampled at a chosen perturbation")
    type_into(browser, n_plants, 6, commit=False)
    length = next(
        e.get_attribute("aria-label")
        for e in browser.find_elements(By.CSS_SELECTOR, "input[aria-label]")
        if e.get_attribute("aria-label").startswith("episode length [s]")
    )
    set_number(browser, length, 80)
    wait(browser, settled(), what="the rerun after the length")
    assert browser.find_element(By.CSS_SELECTOR, f'input[aria-label="{length}"]').get_attribute("value") == "80"
    assert browser.find_element(By.CSS_SELECTOR, f'input[aria-label="{n_plants}"]').get_attribute("value") == "6"
