"""ctxctrl dashboard: ``streamlit run app.py`` (or ``make app``).

The frame only: page navigation and the shared sidebar (controller checkpoint, seed). Pages live in
``pages/views/`` (shared helpers in ``pages/__init__.py``) and only call the ``ctxctrl`` library; every value a user picks lives in ``st.session_state``
(per browser session), models and solvers in ``st.cache_resource`` (shared, never mutated).
"""
import streamlit as st

from ctxctrl import runs
from pages import checkpoint_meta

st.set_page_config(page_title="ctxctrl", page_icon=":material/tune:", layout="wide")

PAGES = [
    st.Page("pages/views/overview.py", title="Overview", icon=":material/home:", default=True),
    st.Page("pages/views/plants.py", title="Plants", icon=":material/factory:"),
    st.Page("pages/views/closed_loop.py", title="Closed loop", icon=":material/sync:"),
    st.Page("pages/views/benchmark.py", title="Benchmark", icon=":material/leaderboard:"),
    st.Page("pages/views/training.py", title="Training", icon=":material/model_training:"),
]
# The page scripts are in pages/views/, not at the top of pages/: Streamlit treats top-level .py files of a
# pages/ folder next to the entry script as a legacy (v1) multipage app and would then run a page on its
# own, without this frame (the first run of a server, every AppTest run). pages/__init__.py holds what the
# pages share; v1 discovery skips it.
navigation = st.navigation(PAGES)

with st.sidebar:
    st.header("Shared settings")
    checkpoints = runs.list_checkpoints()
    if checkpoints:
        labels = [c.label for c in checkpoints]
        choice = st.selectbox("contextual controller checkpoint", labels, key="sidebar_checkpoint",
                              help="Shipped checkpoints, then those of finished training runs (runs/).")
        path = str(checkpoints[labels.index(choice)].path)
        try:
            meta = checkpoint_meta(path)
        except (FileNotFoundError, ValueError) as exc:
            st.error(f"{exc}. Choose another checkpoint.")
            st.session_state["checkpoint_path"] = None
        else:
            st.session_state["checkpoint_path"] = path
            shown = {k: meta[k] for k in ("stage", "iter", "val_m_rmse") if meta.get(k) is not None}
            if shown:
                st.caption(" · ".join(f"validation M-RMSE {v:.4g} %" if k == "val_m_rmse" else f"{k} {v}"
                                      for k, v in shown.items()))
    else:
        st.session_state["checkpoint_path"] = None
        st.info("No controller checkpoint yet: the shipped one is missing and no training run has finished. "
                "Train one on the Training page.")
    st.number_input("seed", min_value=0, max_value=2**31 - 1, value=0, step=1, key="sidebar_seed",
                    help="Seeds every random draw of the pages (plants, noise).")
    st.session_state["seed"] = int(st.session_state["sidebar_seed"])

navigation.run()
