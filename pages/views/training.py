"""Training: launch a short curriculum stage in the background and watch it live; stop it; reuse its checkpoint.

All state is on disk (``runs/<name>/``, :mod:`ctxctrl.training.jobs`): the curves survive a page reload and show in
every browser tab; one training at a time on this machine.
"""

import streamlit as st

from ctxctrl.training import jobs as training_jobs
from ctxctrl.evaluation.reproduce import table3_from_events
from ctxctrl.training.run_folder import STAGE_END
from ctxctrl.training.config import STAGE_NAMES
from pages import (
    PERSIST,
    checkpoint_meta,
    csv_download,
    download_name,
    error,
    out_of_range,
    plant,
    portable_path,
    remember,
    runs_listing,
    share_runs_listing,
    valid_choice,
)

REFRESH_S = 2.0  #: how often the watcher re-reads the runs while one is training [s]
IDLE_REFRESH_S = 10.0  #: how often it looks for a run launched elsewhere while none is training [s]
ss = st.session_state
cls = plant()


def of_this_class(checkpoint) -> bool:
    """Whether a listed checkpoint is a controller of the sidebar's class (one that does not load is not)."""
    try:
        return checkpoint_meta(str(checkpoint.path))["plant"] == cls.name
    except (FileNotFoundError, ValueError):
        return False


st.title("Training")
st.markdown(
    f"Train the contextual controller of the **{cls.name}** (the sidebar's class) through a curriculum "
    "stage (paper Algorithm 2) as a background process. A finished or stopped run's `controller.pt` "
    "appears in the sidebar's checkpoint list when that class is chosen."
)
if "_train_toast" in ss:  # a run the watcher saw end (the page was rerun to refresh the sidebar)
    st.toast(ss.pop("_train_toast"), icon=":material/check_circle:")

listed = runs_listing("form")
busy = next((r.name for r in listed if r.running), None)
if busy:
    st.info(f"Training run **{busy}** is going on; a new launch is refused until it ends or is stopped.")

checkpoints = [c for c in training_jobs.list_checkpoints(listed=listed) if of_this_class(c)]
init_labels = ["fresh weights"] + [c.label for c in checkpoints]
if ss.pop("_train_fresh_name", False):  # the last launch used the name: offer a new one
    ss["train_name"] = training_jobs.default_run_name()
remember(
    train_name=training_jobs.default_run_name(),
    train_stage=2,
    train_iters=50,
    train_batch=16,
    train_init=init_labels[min(1, len(checkpoints))],
    train_extra="",
)
valid_choice("train_init", init_labels)
with st.form("train_form"):
    c1, c2 = st.columns(2)
    c1.text_input(
        "run name (a folder under runs/; an existing run resumes)",
        key="train_name",
        persist_state=PERSIST,
        max_chars=64,
    )
    c2.selectbox(
        "curriculum stage",
        list(STAGE_NAMES),
        key="train_stage",
        persist_state=PERSIST,
        format_func=lambda s: f"{s}: {STAGE_NAMES[s]}",
    )
    c1, c2, c3 = st.columns(3)
    c1.number_input("iterations (1-100000)", step=1, key="train_iters", persist_state=PERSIST)
    c2.number_input("batch size [episodes] (1-4096)", step=1, key="train_batch", persist_state=PERSIST)
    c3.selectbox("initial checkpoint", init_labels, key="train_init", persist_state=PERSIST)
    st.text_area(
        "more settings, one key=value a line (e.g. model.n_layer=4, val_size=32)",
        key="train_extra",
        persist_state=PERSIST,
        height=80,
    )
    launch = st.form_submit_button("Launch training", type="primary")

if launch:
    overrides = [line.strip() for line in ss.train_extra.splitlines() if line.strip()]
    if not any(o.split("=", 1)[0].strip() == "plant" for o in overrides):
        overrides.insert(0, f"plant={cls.name}")  # the sidebar's class
    init_path = None if ss.train_init == init_labels[0] else checkpoints[init_labels.index(ss.train_init) - 1].path
    bad = out_of_range([("the iterations", ss.train_iters, 1, 100_000), ("the batch size", ss.train_batch, 1, 4096)])
    try:
        if bad:
            raise ValueError("; ".join(bad))
        run = training_jobs.launch(
            ss.train_name.strip(),
            stages=int(ss.train_stage),
            max_iters=int(ss.train_iters),
            batch_size=int(ss.train_batch),
            init=init_path,
            overrides=overrides,
        )
    except training_jobs.TrainingBusyError as exc:
        st.error(f"**Not launched:** {exc}")
    except (ValueError, PermissionError) as exc:
        error("Not launched", exc)
    else:
        ss["train_watch_select"] = run.name  # the monitor follows the new run
        ss["_train_followed"] = run.name
        ss["_train_fresh_name"] = True
        share_runs_listing(training_jobs.list_runs(), ["watch"])  # the watcher below sees the new run
        busy = run.name
        st.success(f"Launched run **{run.name}** (PID {run.pid}).")


# ------------------------------------------------------------------------------------------ watch
def show_run(run: training_jobs.Run) -> None:
    """The run's state, progress, curves, stop buttons and output."""
    if run.state == "unreadable":
        st.error(
            f"**{run.name} cannot be read:** {run.problem}. The other runs are not affected; remove or fix this folder."
        )
        return
    progress = run.progress()  # the one source of the metrics, the bar and its text: the log's latest iteration
    unit = f" [{progress.unit}]" if progress.unit else ""
    c = st.columns(4)
    c[0].metric("state", run.state)
    c[1].metric("iteration", progress.count if progress.iteration else "–")
    c[2].metric("last loss", "–" if progress.loss is None else f"{progress.loss:.4g}")
    c[3].metric(
        f"last validation M-RMSE{unit}",
        "–" if progress.validation is None else f"{progress.validation:.4g}",
        help=None
        if progress.validation is None
        else f"median over the validation set, iteration {progress.validation_iteration}",
    )
    if run.running and not run.external:
        st.progress(progress.fraction, text=progress.describe())
        if not progress.iteration:
            st.info(
                "Waiting for the first iteration. It is the slowest by far: the process imports its libraries, "
                "builds the model and draws the first episodes before anything is logged.",
                icon=":material/hourglass_top:",
            )
    if run.state in ("failed", "interrupted"):
        st.warning(run.message)
    if run.external:
        st.info(run.message)
    elif run.running:
        b1, b2, _ = st.columns([2, 2, 3])
        if b1.button("Stop (save and exit)", key="train_stop", icon=":material/stop:", width="stretch"):
            training_jobs.stop(run.name)
            st.toast(f"Asked {run.name} to stop; it saves its controller first.")
        if b2.button(
            "Kill now",
            key="train_kill",
            width="stretch",
            help="SIGKILL: loses the iterations since the last checkpoint; saves no controller",
        ):
            training_jobs.stop(run.name, kill=True)
    elif run.state == "stopped":
        (st.success if run.checkpoint is not None else st.warning)(run.message[0].upper() + run.message[1:] + ".")
    elif run.checkpoint is not None:
        st.success(f"Its controller `{portable_path(run.checkpoint)}` is selectable in the sidebar.")
    if any(e.get("event") in ("iter", "val") for e in run.events):
        st.plotly_chart(run.figure(), key="train_chart")
        csv_download(
            "Training curve (CSV)", run.iterations(), download_name("training_curve", run.name), key="train_csv"
        )
    if any(e.get("event") == STAGE_END for e in run.events):
        st.markdown("finished stages (as the paper's Table 3)")
        try:
            st.dataframe(table3_from_events(run.events, run.name), hide_index=True, key="train_table3", width="stretch")
        except (ValueError, KeyError, TypeError, OSError) as exc:
            st.warning(f"Its finished stages cannot be tabulated: the log's {STAGE_END} records are malformed ({exc}).")
    with st.expander("process output"):
        st.code(run.output_tail(30) or "(nothing yet)", language=None)
    with st.expander("config"):
        st.json(run.config or {})


def watch() -> None:
    """Pick a run and show it; re-run every few seconds, following a run launched elsewhere."""
    all_runs = runs_listing("watch")
    if not all_runs:
        st.info("No training runs yet.")
        return
    by_name = {r.name: r for r in all_runs}
    now_busy = next((r.name for r in all_runs if r.running), None)
    if now_busy and ss.get("_train_followed") != now_busy:  # a new training (this tab, another, a shell)
        ss["train_watch_select"] = ss["_train_followed"] = now_busy
    if ss.get("train_watch_select") not in by_name:
        ss["train_watch_select"] = now_busy or all_runs[0].name
    name = st.selectbox(
        "run", list(by_name), key="train_watch_select", persist_state=PERSIST, format_func=lambda n: by_name[n].label
    )
    run = by_name[name]
    seen = ss.setdefault("_train_seen_state", {})
    was, seen[name] = seen.get(name), run.state
    if was == "running" and not run.running:  # it ended: say so, refresh the sidebar's checkpoint list
        ss["_train_toast"] = f"Training run {name} {run.state}" + (
            f": {run.checkpoint.name} is selectable in the sidebar" if run.checkpoint is not None else ""
        )
        st.rerun(scope="app")
    show_run(run)


remember(train_watch_select=None)
st.fragment(watch, run_every=REFRESH_S if busy else IDLE_REFRESH_S)()
