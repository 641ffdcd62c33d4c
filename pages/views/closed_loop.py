"""Closed loop: edit a step reference, pick plants and noise, run controllers side by side."""
import pandas as pd
import streamlit as st

import ctxctrl
from ctxctrl import evaluate
from ctxctrl.disturbances import schedule_from_table
from ctxctrl.names import KIND_LABELS, display_name
from ctxctrl.plant import MAX_PERTURBATION, PARAMETER_NAMES
from ctxctrl.references import preview_figure, step_reference_from_rows
from pages import (checkpoint_input, checkpoint_path, csv_download, dash_for_missing, download_name, editor_data, editor_result, error,
                   notify_when_done, out_of_range, previous_plants, remember, results_state, seed, show_figure,
                   solver_turn, valid_choice)

DEFAULT_STEPS = pd.DataFrame({"time [s]": [0, 20, 60], "level [%]": [25.0, 21.0, 23.5]})
NO_DISTURBANCES = pd.DataFrame({"time [s]": pd.Series([], dtype=float), "constant": pd.Series([], dtype=str),
                                "change": pd.Series([], dtype=float), "kind": pd.Series([], dtype=str),
                                "ramp [s]": pd.Series([], dtype=float)})
MAX_LENGTH = 3600  #: longest episode [s]
KINDS = ["nominal plant", "sampled at a chosen perturbation", "previously sampled (Plants page)"]
CONTROLLER_KINDS = ["pid", "nmpc-oracle", "nmpc-id", "contextual"]  # KIND_LABELS shows them
ss = st.session_state

st.title("Closed loop")
st.markdown("Give a step reference r; every controller must make X2 follow the reference model's output "
            "y_d = M r. The controllers run on the same plants with the same noise.")
remember(cl_length=100, cl_plant_kind=KINDS[0], cl_level=5.0, cl_n=4, cl_pick="all", cl_noise=False, cl_pvar=0.1,
         cl_mvar=0.1, cl_controllers=["contextual", "pid"], cl_horizon=10, cl_ekf=False)

# ------------------------------------------------------------------------------------------ reference
st.subheader("1 · Step reference")
c_ed, c_prev = st.columns([1, 2])
with c_ed:
    st.number_input(f"episode length [s] (2-{MAX_LENGTH})", step=1, key="cl_length")
    steps = st.data_editor(editor_data("cl_steps", DEFAULT_STEPS), num_rows="dynamic", key="cl_steps",
                           hide_index=True,
                           column_config={"time [s]": st.column_config.NumberColumn(step=1, format="%d"),
                                          "level [%]": st.column_config.NumberColumn(format="%.2f")})
    editor_result("cl_steps", steps)

reference = None
with c_prev:
    bad_length = out_of_range([("the episode length [s]", ss.cl_length, 2, MAX_LENGTH)])
    if bad_length:
        st.error(f"**Fix the episode length:** {bad_length[0]}.")
    else:
        try:
            reference = step_reference_from_rows(zip(steps["time [s]"], steps["level [%]"]), int(ss.cl_length))
        except (ValueError, TypeError) as exc:
            error("Fix the step reference", exc)
        else:
            show_figure(preview_figure(reference), key="cl_preview")

with st.expander("Unmeasured disturbances (changes of the plant's constants; the controllers are not told)"):
    st.caption("Rows of time [s], constant (e.g. F1, X1, T1, T200), change (kind relative: 0.1 = +10 %; kind "
               "value: the new value in the constant's unit) and ramp [s] (0: a step).")
    # the table starts from "cl_disturbance_rows" when a session set one (a preset), else empty
    dist_rows = st.data_editor(editor_data("cl_disturbances", ss.get("cl_disturbance_rows", NO_DISTURBANCES)),
                               num_rows="dynamic", key="cl_disturbances", hide_index=True,
                               column_config={
                                   "constant": st.column_config.SelectboxColumn(options=list(PARAMETER_NAMES)),
                                   "kind": st.column_config.SelectboxColumn(options=["relative", "value"]),
                                   "change": st.column_config.NumberColumn(format="%.4g")})
    editor_result("cl_disturbances", dist_rows)
disturbances, ready = None, reference is not None  # ready: the reference and the disturbances are valid
if reference is not None:
    try:
        disturbances = schedule_from_table(dist_rows.to_dict(orient="records"), int(ss.cl_length))
    except (ValueError, TypeError) as exc:
        error("Fix the disturbances", exc)
        ready = False  # nothing runs until the table is fixed

# ------------------------------------------------------------------------------------------ plants etc.
st.subheader("2 · Plants, noise and controllers")
previous = previous_plants()
kind = st.radio("plants", KINDS, horizontal=True, key="cl_plant_kind")
checkpoint = checkpoint_path()
available = [k for k in CONTROLLER_KINDS if k != "contextual" or checkpoint]
valid_choice("cl_controllers", available, multi=True)
if not checkpoint:
    st.caption("The contextual controller needs a checkpoint (sidebar); none is available yet.")

with st.form("cl_form"):
    if kind == KINDS[1]:
        c1, c2 = st.columns(2)
        c1.slider("perturbation level [± %]", 0.0, 100 * MAX_PERTURBATION, step=0.5, key="cl_level")
        c2.number_input("number of plants (1-32)", step=1, key="cl_n")
    elif kind == KINDS[2]:
        if previous is None:
            st.warning("No plants sampled in this session yet: sample some on the Plants page first.")
        else:
            options = ["all"] + [f"plant {i}" for i in range(len(previous[0]))]
            valid_choice("cl_pick", options)
            st.selectbox(f"which of the {previous[1]}", options, key="cl_pick")
    c1, c2, c3 = st.columns(3)
    c1.toggle("noise", key="cl_noise",
              help="Paper Sec. 5.3: process noise N(0, 0.1 I) on the state, N(0, 0.1) on the measured y.")
    c2.number_input("process noise variance [%², kPa²] (0-10)", step=0.05, key="cl_pvar")
    c3.number_input("measurement noise variance [%²] (0-10)", step=0.05, key="cl_mvar")
    c1, c2 = st.columns([3, 1])
    c1.multiselect("controllers to compare", available, key="cl_controllers", format_func=KIND_LABELS.get)
    c2.number_input("NMPC horizon N [samples] (1-30)", step=1, key="cl_horizon",
                    help="The paper uses 5 and 10; about 10-30 ms per solve at 10.")
    st.toggle("NMPC state from an EKF on the measured output (off: the true state, as in the paper)", key="cl_ekf")
    run = st.form_submit_button("Run comparison", type="primary", disabled=not ready)


def controller_names() -> list[str]:
    """The form's choice as names of :func:`ctxctrl.evaluate.make_controller`."""
    return [f"{k}-{int(ss.cl_horizon)}" if k.startswith("nmpc") else k for k in ss.cl_controllers]


def chosen_plants():
    """The PlantBatch of the form's choice and its description (raises ValueError to show)."""
    if kind == KINDS[0]:
        return ctxctrl.nominal_plant(), "nominal plant"
    if kind == KINDS[1]:
        return (ctxctrl.sample_plants(int(ss.cl_n), perturbation=ss.cl_level / 100, seed=seed()),
                f"{int(ss.cl_n)} plants at ± {ss.cl_level:g} %, seed {seed()}")
    if previous is None:
        raise ValueError("there are no previously sampled plants: sample some on the Plants page, "
                         "or choose another kind of plants")
    if ss.cl_pick == "all":
        return previous
    return previous[0][int(ss.cl_pick.split()[1])], f"{ss.cl_pick} of the {previous[1]}"


def current_inputs() -> dict:
    """What the results below depend on, as the form holds it now."""
    plants = {KINDS[0]: "nominal", KINDS[1]: f"{ss.cl_n} at ± {ss.cl_level:g} %",
              KINDS[2]: f"{ss.cl_pick} of the {previous[1]}" if previous else "none sampled"}[kind]
    uses_nmpc = any(k.startswith("nmpc") for k in ss.cl_controllers)
    return {"reference": None if reference is None else tuple(map(tuple, steps.dropna(how="all").values.tolist())),
            "length [s]": ss.cl_length, "plants": plants, "seed": seed(),
            "noise": f"{ss.cl_pvar:g}, {ss.cl_mvar:g}" if ss.cl_noise else "off",
            "disturbances": tuple(map(tuple, dist_rows.dropna(how="all").values.tolist())) or "none",
            "controllers": [display_name(n, ekf=ss.cl_ekf) for n in controller_names()],
            "NMPC state": ("EKF" if ss.cl_ekf else "true") if uses_nmpc else "–",
            "checkpoint": checkpoint_input() if "contextual" in ss.cl_controllers else "–"}


if run:
    bad = out_of_range([("the process noise variance", ss.cl_pvar, 0, 10),
                        ("the measurement noise variance", ss.cl_mvar, 0, 10),
                        ("the NMPC horizon", ss.cl_horizon, 1, 30)]
                       + ([("the number of plants", ss.cl_n, 1, 32)] if kind == KINDS[1] else []))
    if not ss.cl_controllers:
        st.error("Choose at least one controller to compare.")
    elif bad:
        st.error("**Not run:** " + "; ".join(bad) + ".")
    else:
        try:
            plants, label = chosen_plants()
            noise = ctxctrl.Noise(ss.cl_pvar, ss.cl_mvar) if ss.cl_noise else ctxctrl.Noise()
            names = controller_names()
            inputs = current_inputs()
            bar = st.progress(0.0, text="starting…")
            with solver_turn(names, bar):
                # workers=1: NMPC solves in this process (never fork the server); the lock serialises IPOPT
                result = evaluate.compare(names, plants, reference, noise=noise, seed=seed(), workers=1,
                                          contextual_path=checkpoint, title="closed loop",
                                          disturbances=disturbances if len(disturbances) else None,
                                          nmpc_options={"state_estimate": "ekf" if ss.cl_ekf else "true"},
                                          progress=lambda f, msg: bar.progress(min(1.0, f), text=msg))
            bar.progress(1.0, text="done")
            ss["cl_results"] = {"result": result, "inputs": inputs, "names": names,
                                "label": label + (", noisy" if ss.cl_noise else ", noise-free")
                                + (f", {len(disturbances)} disturbance(s)" if len(disturbances) else "")}
            notify_when_done("Closed-loop comparison")
        except (ValueError, FileNotFoundError) as exc:
            error("Cannot run this comparison", exc)

# ------------------------------------------------------------------------------------------ results
entry = ss.get("cl_results")
if entry:
    result = entry["result"]
    trajs = list(result.trajectories.values())
    st.subheader(f"3 · Results: {entry['label']}")
    results_state(entry, current_inputs())
    for note in result.notes:
        st.warning(note)
    if not trajs:
        st.stop()
    n_ep = trajs[0].batch_size
    episodes = [0]
    if n_ep > 1:
        remember(cl_episodes=list(range(min(n_ep, 4))))
        valid_choice("cl_episodes", range(n_ep), multi=True)
        episodes = st.multiselect("episodes (plants) to plot", list(range(n_ep)), max_selections=8,
                                  key="cl_episodes") or [0]
    show_figure(ctxctrl.comparison_figure(trajs, episodes=episodes), key="cl_chart")
    summary = result.summary_frame()
    st.dataframe(dash_for_missing(summary), hide_index=True, key="cl_summary", width="stretch",
                 column_config={c: st.column_config.NumberColumn(format="%.4f")
                                for c in summary.columns if "[%]" in c or "[ms]" in c})
    st.caption("time per step: the controller's wall time per sample and episode; noise-free, the PID and the "
               "contextual controller run all episodes in one call, so theirs is shared among them. "
               "Infeasible solves: – for controllers that solve no optimisation (PID, contextual).")
    if summary["diverged"].sum():
        st.warning("Some episodes left the plant's physical range and were stopped (their M-RMSE is inf).")
    metrics = result.metrics_frame()
    with st.expander("per-episode metrics"):
        st.dataframe(metrics, hide_index=True, key="cl_metrics")
    if result.identification is not None:
        with st.expander("identification of the plants (for the identified NMPC)"):
            st.dataframe(result.identification.to_frame(), hide_index=True, key="cl_ident")
    parts = ("+".join(entry.get("names", [])), f"seed{entry.get('inputs', {}).get('seed', '')}")
    c1, c2 = st.columns(2)
    with c1:
        csv_download("All trajectories (CSV)", pd.concat([t.to_frame() for t in trajs], ignore_index=True),
                     download_name("closed_loop_trajectories", *parts), key="cl_csv")
    with c2:
        csv_download("Metrics (CSV)", metrics, download_name("closed_loop_metrics", *parts), key="cl_metrics_csv")
