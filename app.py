"""ctxctrl dashboard (placeholder until the dashboard issue lands)."""
import streamlit as st

import ctxctrl

st.set_page_config(page_title="ctxctrl", layout="wide")
st.title("ctxctrl — one controller for a whole class of evaporators")
st.write(f"ctxctrl {ctxctrl.__version__}: the core library is installed. The dashboard pages "
         "(plants, closed loop, benchmark, training) are coming.")
