"""Overview: what the dashboard does and where to start."""
import streamlit as st

import ctxctrl

st.title("ctxctrl — one controller for a whole class of evaporators")
st.markdown(
    "A Transformer **contextual controller**, trained once on simulated evaporators, regulates any evaporator "
    "of the class zero-shot; this dashboard lets you sample such plants, run it against NMPC and PID "
    "baselines, benchmark them and train new controllers.\n\n"
    "**Start** on *Plants* to see how different the evaporators of the class are, then compare controllers "
    "on your own step reference in *Closed loop*.")
cols = st.columns(4)
cols[0].page_link("pages/views/plants.py", label="Plants", icon=":material/factory:")
cols[1].page_link("pages/views/closed_loop.py", label="Closed loop", icon=":material/sync:")
cols[2].page_link("pages/views/benchmark.py", label="Benchmark", icon=":material/leaderboard:")
cols[3].page_link("pages/views/training.py", label="Training", icon=":material/model_training:")
st.caption(f"ctxctrl {ctxctrl.__version__} · the sidebar's checkpoint and seed apply to every page.")
