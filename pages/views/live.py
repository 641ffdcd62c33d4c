"""Live: watch a running ``ctxctrl serve`` loop from its log (PV, SP, MVs, mode, holds and fallbacks).

The page only reads the log file the loop appends to (``[loop] log`` of its config); a fragment re-reads it
every few seconds on the main thread. Nothing here talks to the OPC UA server.
"""

import streamlit as st

from ctxctrl import plants
from ctxctrl.safe_io import BadFileError
from ctxctrl.live import read_serve_log, serve_figure
from pages import remember

st.title("Live: a running serve loop")
st.markdown(
    "Start a loop with `ctxctrl serve --config loop.toml` (and, to try it on one machine, a simulated "
    "plant with `ctxctrl plant-server`; see the README's *Running against a plant*), then give its log "
    "file here. The chart follows the loop: manual samples grey, holds orange, fallbacks red."
)
remember(live_log="serve.jsonl", live_window=600)
st.text_input("serve log (JSONL)", key="live_log", help="The `[loop] log` file of the loop's config.")
st.number_input(
    "samples shown",
    min_value=10,
    max_value=5000,
    step=10,
    key="live_window",
    help="The latest samples of the log, at most 5000.",
)


@st.fragment(run_every=2.0)
def follow(path: str, window: int) -> None:
    try:
        frame, events = read_serve_log(path, max_samples=int(window))
    except (BadFileError, OSError, ValueError) as exc:
        st.error(f"{path}: {exc}")
        return
    start = next((e for e in reversed(events) if e.get("event") == "start"), {})
    name = start.get("plant")
    cls = plants.get(name) if isinstance(name, str) and name in plants.names() else plants.get(None)
    if not len(frame):
        st.info(f"{path}: no samples yet (the file is missing or empty); this view refreshes every 2 s.")
        return
    last = frame.iloc[-1]
    cols = st.columns(4)
    cols[0].metric("mode", str(last["mode"]) or "–")
    cols[1].metric(f"PV [{cls.output.unit}]", f"{last['PV']:.4g}", f"SP {last['SP']:.4g}", delta_color="off")
    cols[2].metric("samples / overruns", f"{len(frame)} / {int(frame['overrun'].fillna(0).sum())}")
    cols[3].metric("latency (median)", f"{1e3 * frame['latency_s'].median():.1f} ms")
    st.caption(
        f"status: {last['status']} · controller {start.get('controller', '?')} on the {cls.name} · "
        f"endpoint {start.get('endpoint', '?')}"
    )
    st.plotly_chart(serve_figure(frame, cls), use_container_width=True)
    if events:
        st.dataframe([{k: str(v)[:120] for k, v in e.items()} for e in events[-20:]], hide_index=True)


follow(st.session_state["live_log"], st.session_state["live_window"])
