"""Training: launch a short curriculum stage in the background and watch it live; stop it; reuse its checkpoint.

All state is on disk (``runs/<name>/``, :mod:`ctxctrl.runs`): the curves survive a page reload and show in
every browser tab; one training at a time on this machine.
"""
import streamlit as st

from ctxctrl import runs
from ctxctrl.reproduce import table3
from ctxctrl.train import STAGE_NAMES
from pages import csv_download, error

REFRESH_S = 2.0  #: how often the watcher re-reads a running run's log [s]

st.title("Training")
st.markdown("Train the contextual controller through a curriculum stage (paper Algorithm 2) as a background "
            "process. A finished run's `controller.pt` appears in the sidebar's checkpoint list.")

busy = runs.active_run()
if busy:
    st.info(f"Training run **{busy}** is going on; a new launch is refused until it ends or is stopped.")

checkpoints = runs.list_checkpoints()
if st.session_state.pop("train_fresh_name", False) or "train_name" not in st.session_state:  # a launch used it
    st.session_state["train_name"] = runs.default_run_name()
with st.form("train_form"):
    c1, c2 = st.columns(2)
    name = c1.text_input("run name (a folder under runs/; an existing run resumes)", key="train_name", max_chars=64)
    stage = c2.selectbox("curriculum stage", list(STAGE_NAMES), index=1, key="train_stage",
                         format_func=lambda s: f"{s}: {STAGE_NAMES[s]}")
    c1, c2, c3 = st.columns(3)
    iters = c1.number_input("iterations", 1, 100_000, 50, key="train_iters")
    batch = c2.number_input("batch size [episodes]", 1, 4096, 16, key="train_batch")
    init_labels = ["fresh weights"] + [c.label for c in checkpoints]
    init = c3.selectbox("initial checkpoint", init_labels, index=min(1, len(checkpoints)), key="train_init")
    extra = st.text_area("more settings, one key=value a line (e.g. model.n_layer=4, val_size=32)", "",
                         key="train_extra", height=80)
    launch = st.form_submit_button("Launch training", type="primary")

if launch:
    overrides = [line.strip() for line in extra.splitlines() if line.strip()]
    init_path = None if init == init_labels[0] else checkpoints[init_labels.index(init) - 1].path
    try:
        run = runs.launch(name.strip(), stages=int(stage), max_iters=int(iters), batch_size=int(batch),
                          init=init_path, overrides=overrides)
    except runs.TrainingBusyError as exc:
        st.error(f"**Not launched:** {exc}")
    except (ValueError, PermissionError) as exc:
        error("Not launched", exc)
    else:
        st.session_state["train_watch"] = run.name
        st.session_state["train_fresh_name"] = True
        st.success(f"Launched run **{run.name}** (PID {run.pid}).")

# ------------------------------------------------------------------------------------------ watch
all_runs = runs.list_runs()
if not all_runs:
    st.info("No training runs yet.")
    st.stop()
names = [r.name for r in all_runs]
states = {r.name: r.state for r in all_runs}
preferred = st.session_state.get("train_watch") or busy or names[0]
watched = st.selectbox("run", names, index=names.index(preferred) if preferred in names else 0,
                       key="train_watch_select",
                       format_func=lambda n: f"{n} ({states[n]})")


def watch(name: str) -> None:
    """The run's state, curves, stop buttons and output; re-run every REFRESH_S while it runs."""
    try:
        run = runs.run_status(name)
    except ValueError as exc:
        error("Cannot read this run", exc)
        return
    seen = st.session_state.setdefault("train_seen_state", {})
    was, seen[name] = seen.get(name), run.state
    if was == "running" and not run.running:
        st.rerun(scope="app")  # refresh the sidebar's checkpoint list and stop the timer
    it, val = run.iterations(), run.validations()
    c = st.columns(4)
    c[0].metric("state", run.state)
    c[1].metric("iteration", "–" if run.last_iteration is None else run.last_iteration)
    c[2].metric("last loss", "–" if it.empty else f"{it['loss'].iloc[-1]:.4g}")
    c[3].metric("last validation M-RMSE [%]", "–" if val.empty else f"{val['median M-RMSE [%]'].iloc[-1]:.4g}")
    if run.state in ("failed", "interrupted"):
        st.warning(run.message)
    if run.external:
        st.info(run.message)
    elif run.running:
        b1, b2, _ = st.columns([1, 1, 4])
        if b1.button("Stop (save and exit)", key="train_stop", icon=":material/stop:"):
            runs.stop(name)
            st.toast(f"Asked {name} to stop; it saves a checkpoint first.")
        if b2.button("Kill now", key="train_kill", help="SIGKILL: loses the iterations since the last checkpoint"):
            runs.stop(name, kill=True)
    elif run.checkpoint is not None:
        st.success(f"Its controller `{run.checkpoint}` is selectable in the sidebar.")
    if not it.empty or not val.empty:
        st.plotly_chart(run.figure(), key="train_chart")
        csv_download("Training curve (CSV)", it, f"{name}_training.csv", key="train_csv")
    elif run.running:
        st.caption("Starting (importing, building the validation set)…")
    if any(e.get("event") == "stage_end" for e in run.events):
        st.markdown("finished stages (as the paper's Table 3)")
        st.dataframe(table3(run.path / "log.jsonl"), hide_index=True, key="train_table3")
    with st.expander("process output"):
        st.code(run.output_tail(30) or "(nothing yet)", language=None)
    with st.expander("config"):
        st.json(run.config or {})


is_running = states[watched] == "running"
st.fragment(watch, run_every=REFRESH_S if is_running else None)(watched)
