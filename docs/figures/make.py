"""The README's static figures, rendered from the committed code: ``make figures``.

``disturbance.png``: one ±5 % plant holding X2 at 25 % when its feed flow F1 steps up 20 % at 100 s,
unmeasured, under the shipped contextual controller, the PID, the plain identified NMPC and the
offset-free one. The Plotly figure is drawn by headless Chromium (Debian's ``chromium`` and
``chromedriver``, as for the browser tests) and saved as a PNG.
"""

import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ctxctrl import sample_plants
from ctxctrl.evaluation import comparison
from ctxctrl.sim.disturbances import DisturbanceSchedule
from ctxctrl.sim.trajectory import comparison_figure, style_figure

HERE = Path(__file__).resolve().parent
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--window-size=1100,1200",
]


def disturbance_figure():
    plants = sample_plants(1, 0.05, seed=11)
    reference = np.full(300, 25.0)
    result = comparison.compare(
        ["contextual", "pid", "nmpc-id-10", "nmpc-id-10-of"],
        plants,
        reference,
        seed=0,
        workers=1,
        disturbances=DisturbanceSchedule([(100.0, "F1", 0.2)]),
        title="feed step",
    )
    fig = style_figure(comparison_figure(list(result.trajectories.values())))
    fig.update_layout(title="F1 +20 % at 100 s (unmeasured), X2 held at 25 %", width=1050, height=900)
    return fig, result


def render_png(fig, out: Path) -> None:
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for flag in FLAGS:
        options.add_argument(flag)
    service = webdriver.ChromeService(executable_path=shutil.which("chromedriver") or "/usr/bin/chromedriver")
    driver = webdriver.Chrome(service=service, options=options)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            page = Path(tmp) / "figure.html"
            fig.write_html(
                page,
                include_plotlyjs=True,
                full_html=True,  # plotly.js inline: no network
                config={"displayModeBar": False},
            )
            driver.get(page.as_uri())
            for _ in range(60):
                if driver.execute_script("return document.querySelector('.main-svg') !== null"):
                    break
                time.sleep(0.5)
            time.sleep(1.0)  # let the traces finish drawing
            driver.find_element("css selector", ".plotly-graph-div").screenshot(str(out))
    finally:
        driver.quit()


def main() -> int:
    fig, result = disturbance_figure()
    out = HERE / "disturbance.png"
    render_png(fig, out)
    print(result.summary_frame()[["controller", "M-RMSE median [%]"]].to_string(index=False))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
