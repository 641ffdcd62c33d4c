"""Live: watch a running ``ctxctrl serve`` loop from its log (its state, PV, SP, MVs, holds and fallbacks).

The page reads the log file the loop appends to (``[loop] log`` of its config), and only inside the folder
:func:`ctxctrl.apps.live.log_folder` names; a fragment re-reads what was appended every few seconds on the main thread
(:class:`ctxctrl.apps.live.ServeLogTail`, bounded whatever the log's size). Nothing here talks to the OPC UA server.
Where Streamlit's login is configured (an ``[auth]`` section in ``.streamlit/secrets.toml``) a logged-in operator
may also send the loop a request (manual/auto, a set-point; :func:`ctxctrl.apps.live.send_request`), which the loop
applies within its own limits; without a login no such control is drawn.
"""

import streamlit as st

from ctxctrl import plants
from ctxctrl.apps.live import (
    LOG_FOLDER_ENV,
    MAX_WINDOW,
    ServeLogTail,
    log_folder,
    loop_state,
    operator,
    request_outcome,
    resolve_log,
    send_request,
    serve_figure,
)
from ctxctrl.apps.serve.requests import REQUEST_MODES
from ctxctrl.core.safe_io import BadFileError
from pages import PERSIST, out_of_range, remember, show_figure

REFRESH_S = 2.0  #: how often the page re-reads the log [s]
WINDOW = (10, MAX_WINDOW)  #: the samples a chart may show
OVERRUN_WARN = 0.05  #: warn when more than this share of the shown samples overran their period
BADGE = {"green": "green", "orange": "orange", "red": "red", "grey": "gray"}

st.title("Live: a running serve loop")
st.markdown(
    "Start a loop with `ctxctrl serve --config loop.toml` (and, to try it on one machine, a simulated "
    "plant with `ctxctrl plant-server`; see the README's *Running against a plant*), then give its log "
    "file here. The chart follows the loop: manual samples grey, holds orange, fallbacks red; dotted lines are "
    "the inputs' bounds."
)
remember(live_log="serve.jsonl", live_window=600)
folder = log_folder()
st.text_input(
    "serve log (JSONL)",
    key="live_log",
    persist_state=PERSIST,
    help=f"The `[loop] log` file of the loop's config, relative to {folder} (the folder this dashboard reads serve "
    f"logs from; `{LOG_FOLDER_ENV}=<folder> make app` names another).",
)
st.number_input(
    f"samples shown ({WINDOW[0]}-{WINDOW[1]})",
    step=10,
    key="live_window",
    persist_state=PERSIST,
    help=f"The latest samples of the log, {WINDOW[0]} to {WINDOW[1]}; the totals count the whole run.",
)
bad = out_of_range([("the samples shown", st.session_state["live_window"], *WINDOW)])
if bad:
    st.error(f"**Fix the samples shown:** {bad[0]}.")
    st.stop()


def tail_of(path: str, window: int) -> ServeLogTail:
    """This session's tail of ``path`` (kept between refreshes: each reads only what was appended)."""
    tail = st.session_state.get("_live_tail")
    if tail is None or tail.path != path or tail.max_samples != window:
        tail = st.session_state["_live_tail"] = ServeLogTail(path, max_samples=window)
    return tail


def loop_class(start: dict):
    """The plant class the loop's start event names (the default class for an older log)."""
    name = start.get("plant")
    return plants.get(name) if isinstance(name, str) and name in plants.names() else plants.get(None)


def login_configured() -> bool:
    """Whether Streamlit's OIDC login is configured (an ``[auth]`` section in ``.streamlit/secrets.toml``)."""
    try:
        return bool(st.secrets.load_if_toml_exists() and "auth" in st.secrets)
    except Exception:  # an unreadable secrets file: no login, so no control
        return False


@st.fragment
def requests_panel(name: str) -> None:
    """Manual/auto and a set-point for a logged-in operator of a loop that reads requests; nothing otherwise."""
    auth = login_configured()
    who = operator(st.user.to_dict() if auth else None, auth)
    if not auth:
        st.caption(
            "Manual/auto and set-point requests are offered to a logged-in operator only, and this dashboard has no "
            "login configured (docs/dashboard.md, *Operator requests*)."
        )
        return
    if who is None:
        st.button("Log in to send the loop requests", on_click=st.login, icon=":material/login:")
        return
    tail = st.session_state.get("_live_tail")
    try:
        path = resolve_log(name, folder)
    except ValueError:
        return
    if tail is None or tail.path != path or not tail.start:
        return
    start, cls = tail.start, loop_class(tail.start)
    st.subheader("Requests to the loop")
    cols = st.columns([4, 1])
    cols[0].caption(f"logged in as {who}; the serve log names you in every request")
    cols[1].button("Log out", on_click=st.logout, key="live_logout")
    if start.get("requests") is not True:
        st.info("This loop does not read requests: start it with `requests = true` in its `[loop]` section.")
        return
    lo, hi = cls.setpoint_range
    unit = cls.output.unit
    with st.form("live_request"):
        mode = st.radio("mode", REQUEST_MODES, horizontal=True, key="live_req_mode", help="manual: no MV written")
        change = st.checkbox("change the set-point", key="live_req_change")
        st.number_input(
            f"set-point [{unit}] ({lo:g}-{hi:g})",
            value=None,
            key="live_req_sp",
            help=f"The {cls.name}'s set-point range; the loop writes it once to its SP tag.",
        )
        sent = st.form_submit_button("Send to the loop", icon=":material/send:")
    if sent:
        sp = st.session_state["live_req_sp"] if change else None
        bad = out_of_range([(f"the set-point [{unit}]", sp, lo, hi)]) if change else []
        if bad:
            st.error(f"**Not sent:** {bad[0]}.")
        else:
            try:
                send_request(path, who, start, mode, sp, plant=cls)
            except (PermissionError, ValueError, OSError) as exc:
                st.error(f"**Not sent:** {exc}")
            else:
                st.success("Sent: the loop applies it at its next sample (see the events).")
    req, outcome = request_outcome(path, tail.events, plant=cls)
    if req is not None:
        sp_text = "SP unchanged" if req.setpoint is None else f"SP {req.setpoint:g} {unit}"
        st.caption(f"last request: {req.mode}, {sp_text}, by {req.user}: {outcome}")


@st.fragment(run_every=REFRESH_S)
def follow(name: str, window: int) -> None:
    try:
        path = resolve_log(name, folder)
        tail = tail_of(path, window)
        frame, events = tail.refresh()
    except (BadFileError, OSError, ValueError) as exc:
        st.error(f"**{name}:** {exc}")
        return
    if not tail.exists:
        st.info(f"{name}: no such file in {folder} yet; this view looks again every {REFRESH_S:g} s.")
        return
    if not tail.is_serve_log:
        st.error(f"{name} is not a serve log: none of its lines is a `ctxctrl serve` sample or event.")
        return
    start = tail.start
    cls = loop_class(start)
    state = loop_state(tail)
    st.markdown(f"### :{BADGE[state.colour]}-badge[{state.state}] {state.detail}")
    if not len(frame):
        st.info(f"{name}: no samples yet; this view refreshes every {REFRESH_S:g} s.")
        return
    last = frame.iloc[-1]
    n, total = len(frame), int(last["k"]) + 1 if last["k"] == last["k"] else len(frame)
    overruns_shown = int((frame["overrun"].fillna(0) > 0).sum())
    overruns_total = int(last["overruns"]) if last["overruns"] == last["overruns"] else overruns_shown
    holds, fallbacks = int(frame["held"].sum()), int(frame["fallback"].sum())
    cols = st.columns(5)
    cols[0].metric("mode", (str(last["mode"]) or "–") if state.running else "–", help="of the last sample")
    cols[1].metric(
        f"{'PV' if state.running else 'last PV'} [{cls.output.unit}]",
        f"{last['PV']:.4g}",
        f"SP {last['SP']:.4g}",
        delta_color="off",
    )
    cols[2].metric("samples shown / run", f"{n} / {total}")
    cols[3].metric("overruns shown / run", f"{overruns_shown} / {overruns_total}")
    cols[4].metric("holds / fallbacks shown", f"{holds} / {fallbacks}")
    if overruns_shown > OVERRUN_WARN * n:
        st.warning(
            f"{overruns_shown} of the {n} samples shown ({100 * overruns_shown / n:.0f} %) ended after the next was "
            "due (overruns: the loop skipped samples). Lengthen `loop.period_s` or make the step cheaper.",
            icon=":material/timer_off:",
        )
    if holds and state.running:
        st.warning(
            f"{holds} of the {n} samples shown held the MVs (nothing written): see the status column of the events "
            "and the loop's hold rules in the README.",
            icon=":material/pause_circle:",
        )
    st.caption(
        f"status: {last['status']} · controller {start.get('controller', '?')} on the {cls.name} · "
        f"endpoint {start.get('endpoint', '?')} · latency (median) {1e3 * frame['latency_s'].median():.1f} ms"
    )
    show_figure(serve_figure(frame, cls), key="live_chart")
    if events:
        st.dataframe([{k: str(v)[:120] for k, v in e.items()} for e in events[-20:]], hide_index=True)


follow(st.session_state["live_log"], int(st.session_state["live_window"]))
requests_panel(st.session_state["live_log"])
