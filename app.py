"""ctxctrl dashboard: ``streamlit run app.py`` (or ``make app``).

The frame only: page navigation and the shared sidebar (plant class, controller checkpoint of that class, seed).
Pages live in
``pages/views/`` (shared helpers in ``pages/__init__.py``) and only call the ``ctxctrl`` library; every value
a user picks lives in ``st.session_state`` (per browser session and plant class, kept across pages by
Streamlit's ``persist_state="session"`` on every remembered widget, ``pages.PERSIST``, and across classes by
``pages.switch_plant``), models and solvers in ``st.cache_resource`` (shared, never mutated). It listens on
localhost only (``.streamlit/config.toml``); the README says how to open it to a network.
"""

import streamlit as st

from ctxctrl import plants
from ctxctrl.training import jobs as training_jobs
from pages import (
    PERSIST,
    checkpoint_caption,
    checkpoint_label_of,
    checkpoint_meta,
    keep_widget_state,
    out_of_range,
    pending_scenario,
    plant,
    remember,
    share_checkpoints,
    share_runs_listing,
    switch_plant,
    valid_choice,
)

st.set_page_config(page_title="ctxctrl", page_icon=":material/tune:", layout="wide")

PAGES = [
    st.Page("pages/views/overview.py", title="Overview", icon=":material/home:", default=True),
    st.Page("pages/views/plants.py", title="Plants", icon=":material/factory:"),
    st.Page("pages/views/closed_loop.py", title="Closed loop", icon=":material/sync:"),
    st.Page("pages/views/benchmark.py", title="Benchmark", icon=":material/leaderboard:"),
    st.Page("pages/views/training.py", title="Training", icon=":material/model_training:"),
    st.Page("pages/views/live.py", title="Live", icon=":material/sensors:"),
]
# The page scripts are in pages/views/, not at the top of pages/: Streamlit treats top-level .py files of a
# pages/ folder next to the entry script as a legacy (v1) multipage app and would then run a page on its
# own, without this frame (the first run of a server, every AppTest run). pages/__init__.py holds what the
# pages share; v1 discovery skips it.
navigation = st.navigation(PAGES)
keep_widget_state()  # before any widget: the pages' inputs survive a visit to the other pages

scenario = pending_scenario(navigation.url_path)  # a shared link or a loaded file: its class, seed, checkpoint
given = scenario.values if scenario else {}
for field, widget in (("plant", "sidebar_plant"), ("seed", "sidebar_seed")):
    if field in given:
        st.session_state[widget] = given[field]
with st.sidebar:
    st.header("Shared settings")
    remember(sidebar_plant=plants.DEFAULT)
    st.selectbox(
        "plant class",
        plants.names(),
        key="sidebar_plant",
        persist_state=PERSIST,
        help="Every page's signals, units, ranges and defaults follow the class; each class keeps its own "
        "inputs and results while you look at another.",
    )  # the class's name (as --plant takes it): its title is longer than the sidebar is wide, so it comes below
    switch_plant(st.session_state["sidebar_plant"])  # before any page widget: that class's inputs come back
    cls = plant()
    st.caption(cls.title)
    listed = training_jobs.list_runs()
    share_runs_listing(listed)  # the Training page uses this look at runs/ instead of its own
    offered, problems = [], {}
    for c in training_jobs.list_checkpoints(listed=listed):  # this class's controllers (and those that do not load)
        try:
            meta = checkpoint_meta(str(c.path))
        except (FileNotFoundError, ValueError) as exc:
            problems[c.label] = exc
            offered.append(c)
        else:
            if meta["plant"] == cls.name:
                offered.append(c)
    st.session_state["checkpoint_path"] = None
    share_checkpoints({c.label: str(c.path) for c in offered})
    if offered:
        labels = [c.label for c in offered]
        if "checkpoint" in given:
            wanted = checkpoint_label_of(given["checkpoint"], {c.label: c.path for c in offered})
            if wanted is None:
                st.error(
                    f"The scenario's checkpoint {given['checkpoint']} is not one of the {cls.name}'s; kept this one."
                )
            else:
                st.session_state["sidebar_checkpoint"] = wanted
        remember(sidebar_checkpoint=labels[0])
        valid_choice("sidebar_checkpoint", labels)
        choice = st.selectbox(
            "contextual controller checkpoint",
            labels,
            key="sidebar_checkpoint",
            persist_state=PERSIST,
            help=f"The {cls.name}'s controllers: shipped ones, then those of finished or stopped "
            "training runs (runs/). A controller of another class is not offered.",
        )
        path = str(offered[labels.index(choice)].path)
        if choice in problems:
            st.error(f"{problems[choice]}. Choose another checkpoint.")
        else:
            st.session_state["checkpoint_path"] = path
            st.caption(checkpoint_caption(checkpoint_meta(path), path))
    else:
        st.info(
            f"No contextual controller for the {cls.name} yet: no shipped one and no finished training run "
            "of this class. The PID and the NMPCs work on every page; train one on the Training page."
        )
    remember(sidebar_seed=0)
    st.number_input(
        "seed",
        step=1,
        key="sidebar_seed",
        persist_state=PERSIST,
        help="Seeds every random draw of the pages (plants, noise); a whole number in [0, 2147483647].",
    )
    bad_seed = out_of_range([("the seed", st.session_state["sidebar_seed"], 0, 2**31 - 1)])
    if bad_seed:
        st.error(bad_seed[0] + ". Pages wait until it is fixed.")
    else:
        st.session_state["seed"] = int(st.session_state["sidebar_seed"])

if bad_seed:
    st.stop()
navigation.run()
