"""Closed loop: edit a step reference, pick plants and noise, run controllers side by side."""
import numpy as np
import pandas as pd
import streamlit as st
from plotly.subplots import make_subplots

import ctxctrl
from ctxctrl import evaluate
from ctxctrl.disturbances import schedule_from_table
from ctxctrl.plant import MAX_PERTURBATION, PAPER_X0, PARAMETER_NAMES
from pages import checkpoint_path, csv_download, error, previous_plants, seed, solver_turn

CONTEXTUAL, ORACLE, IDENTIFIED, PID = ("contextual controller", "NMPC oracle", "NMPC identified",
                                       "PID (tuned on the nominal plant)")
DEFAULT_STEPS = pd.DataFrame({"time [s]": [0, 20, 60], "level [%]": [25.0, 21.0, 23.5]})
NO_DISTURBANCES = pd.DataFrame({"time [s]": pd.Series([], dtype=float), "constant": pd.Series([], dtype=str),
                                "change": pd.Series([], dtype=float), "kind": pd.Series([], dtype=str),
                                "ramp [s]": pd.Series([], dtype=float)})

st.title("Closed loop")
st.markdown("Give a step reference r; every controller must make X2 follow the reference model's output "
            "y_d = M r. The controllers run on the same plants with the same noise.")

# ------------------------------------------------------------------------------------------ reference
st.subheader("1 · Step reference")
c_ed, c_prev = st.columns([1, 2])
with c_ed:
    length = st.number_input("episode length [s]", 2, 3600, 100, key="cl_length")
    steps = st.data_editor(DEFAULT_STEPS, num_rows="dynamic", key="cl_steps", hide_index=True,
                           column_config={"time [s]": st.column_config.NumberColumn(step=1, format="%d"),
                                          "level [%]": st.column_config.NumberColumn(format="%.2f")})


def parse_reference(frame: pd.DataFrame, n: int) -> np.ndarray:
    """Reference (n,) [%] from the editor's rows; raises ValueError saying which row to fix."""
    frame = frame.dropna(how="all")
    partial = frame[frame.isna().any(axis=1)]
    if len(partial):
        raise ValueError(f"rows {[int(i) + 1 for i in partial.index]} need both a time [s] and a level [%]")
    rows = list(zip(frame["time [s]"].astype(float), frame["level [%]"].astype(float)))
    return ctxctrl.step_reference(rows, length=n)


reference = None
with c_prev:
    try:
        reference = parse_reference(steps, int(length))
    except (ValueError, TypeError) as exc:
        error("Fix the step reference", exc)
    else:
        y_d = ctxctrl.REFERENCE_MODEL.simulate(reference[None], [PAPER_X0[0]])[0]
        t = np.arange(len(reference))
        fig = make_subplots(rows=1, cols=1)
        fig.add_scatter(x=t, y=reference, name="r", line=dict(color="black", dash="dot", shape="hv"))
        fig.add_scatter(x=t, y=y_d, name="y_d (reference model)", line=dict(color="gray", dash="dash"))
        fig.update_layout(height=260, margin=dict(l=50, r=10, t=30, b=30), title="preview: r and y_d",
                          xaxis_title="time [s]", yaxis_title="X2 [%]")
        st.plotly_chart(fig, key="cl_preview")

with st.expander("Unmeasured disturbances (changes of the plant's constants; the controllers are not told)"):
    st.caption("Rows of time [s], constant (e.g. F1, X1, T1, T200), change (kind relative: 0.1 = +10 %; kind "
               "value: the new value in the constant's unit) and ramp [s] (0: a step).")
    # the table starts from "cl_disturbance_rows" when a session set one (a preset), else empty
    dist_rows = st.data_editor(st.session_state.get("cl_disturbance_rows", NO_DISTURBANCES), num_rows="dynamic",
                               key="cl_disturbances", hide_index=True,
                               column_config={
                                   "constant": st.column_config.SelectboxColumn(options=list(PARAMETER_NAMES)),
                                   "kind": st.column_config.SelectboxColumn(options=["relative", "value"]),
                                   "change": st.column_config.NumberColumn(format="%.4g")})
disturbances = None
try:
    disturbances = schedule_from_table(dist_rows.to_dict(orient="records"), int(length))
except (ValueError, TypeError) as exc:
    error("Fix the disturbances", exc)
    reference = None  # nothing runs until the table is fixed

# ------------------------------------------------------------------------------------------ plants etc.
st.subheader("2 · Plants, noise and controllers")
previous = previous_plants()
kinds = ["nominal plant", "sampled at a chosen perturbation", "previously sampled (Plants page)"]
kind = st.radio("plants", kinds, horizontal=True, key="cl_plant_kind")
checkpoint = checkpoint_path()
available = [PID, ORACLE, IDENTIFIED] + ([CONTEXTUAL] if checkpoint else [])
if not checkpoint:
    st.caption("The contextual controller needs a checkpoint (sidebar); none is available yet.")

with st.form("cl_form"):
    if kind == kinds[1]:
        c1, c2 = st.columns(2)
        level = c1.slider("perturbation level [± %]", 0.0, 100 * MAX_PERTURBATION, 5.0, 0.5, key="cl_level")
        n_plants = c2.number_input("number of plants", 1, 32, 4, key="cl_n")
    elif kind == kinds[2]:
        if previous is None:
            st.warning("No plants sampled in this session yet: sample some on the Plants page first.")
            pick = None
        else:
            options = ["all"] + [f"plant {i}" for i in range(len(previous[0]))]
            pick = st.selectbox(f"which of the {previous[1]}", options, key="cl_pick")
    c1, c2, c3 = st.columns(3)
    noisy = c1.toggle("noise", value=False, key="cl_noise",
                      help="Paper Sec. 5.3: process noise N(0, 0.1 I) on the state, N(0, 0.1) on the measured y.")
    process_var = c2.number_input("process noise variance [%², kPa²]", 0.0, 10.0, 0.1, 0.05, key="cl_pvar")
    meas_var = c3.number_input("measurement noise variance [%²]", 0.0, 10.0, 0.1, 0.05, key="cl_mvar")
    c1, c2 = st.columns([3, 1])
    chosen = c1.multiselect("controllers to compare", available,
                            default=[c for c in (CONTEXTUAL, PID) if c in available], key="cl_controllers")
    horizon = c2.number_input("NMPC horizon [samples]", 1, 30, 10, key="cl_horizon",
                              help="The paper uses 5 and 10; about 10-30 ms per solve at 10.")
    ekf = st.toggle("NMPC state from an EKF on the measured output (off: the true state, as in the paper)",
                    value=False, key="cl_ekf")
    run = st.form_submit_button("Run comparison", type="primary", disabled=reference is None)


def chosen_plants():
    """The PlantBatch of the form's choice (raises ValueError to show)."""
    if kind == kinds[0]:
        return ctxctrl.nominal_plant(), "nominal plant"
    if kind == kinds[1]:
        return (ctxctrl.sample_plants(int(n_plants), perturbation=level / 100, seed=seed()),
                f"{int(n_plants)} plants at ± {level:g} %, seed {seed()}")
    if previous is None or pick is None:
        raise ValueError("there are no previously sampled plants: sample some on the Plants page, "
                         "or choose another kind of plants")
    if pick == "all":
        return previous
    return previous[0][int(pick.split()[1])], f"{pick} of the {previous[1]}"


def controller_names() -> list[str]:
    """The form's choice as names of :func:`ctxctrl.evaluate.make_controller`."""
    table = {CONTEXTUAL: "contextual", PID: "pid", ORACLE: f"nmpc-oracle-{int(horizon)}",
             IDENTIFIED: f"nmpc-id-{int(horizon)}"}
    return [table[c] for c in chosen]


if run:
    if not chosen:
        st.error("Choose at least one controller to compare.")
    else:
        try:
            plants, label = chosen_plants()
            noise = ctxctrl.Noise(process_var, meas_var) if noisy else ctxctrl.Noise()
            names = controller_names()
            bar = st.progress(0.0, text="starting…")
            with solver_turn(names, bar):
                # workers=1: NMPC solves in this process (never fork the server); the lock serialises IPOPT
                result = evaluate.compare(names, plants, reference, noise=noise, seed=seed(), workers=1,
                                          contextual_path=checkpoint, title="closed loop",
                                          disturbances=disturbances if len(disturbances) else None,
                                          nmpc_options={"state_estimate": "ekf" if ekf else "true"},
                                          progress=lambda f, msg: bar.progress(min(1.0, f), text=msg))
            bar.progress(1.0, text="done")
            st.session_state["cl_results"] = {"result": result,
                                              "label": label + (", noisy" if noisy else ", noise-free")
                                              + (f", {len(disturbances)} disturbance(s)" if len(disturbances) else "")}
        except (ValueError, FileNotFoundError) as exc:
            error("Cannot run this comparison", exc)

# ------------------------------------------------------------------------------------------ results
entry = st.session_state.get("cl_results")
if entry:
    result = entry["result"]
    trajs = list(result.trajectories.values())
    st.subheader(f"3 · Results: {entry['label']}")
    for note in result.notes:
        st.warning(note)
    if not trajs:
        st.stop()
    n_ep = trajs[0].batch_size
    episodes = [0]
    if n_ep > 1:
        episodes = st.multiselect("episodes (plants) to plot", list(range(n_ep)), default=list(range(min(n_ep, 4))),
                                  max_selections=8, key="cl_episodes") or [0]
    st.plotly_chart(ctxctrl.comparison_figure(trajs, episodes=episodes), key="cl_chart")
    summary = result.summary_frame()
    st.dataframe(summary, hide_index=True, key="cl_summary",
                 column_config={c: st.column_config.NumberColumn(format="%.4f")
                                for c in summary.columns if "[%]" in c or "[ms]" in c})
    st.caption("time per step: the controller's wall time per sample and episode; noise-free, the PID and the "
               "contextual controller run all episodes in one call, so theirs is shared among them.")
    if summary["diverged"].sum():
        st.warning("Some episodes left the plant's physical range and were stopped (their M-RMSE is inf).")
    metrics = result.metrics_frame()
    with st.expander("per-episode metrics"):
        st.dataframe(metrics, hide_index=True, key="cl_metrics")
    if result.identification is not None:
        with st.expander("identification of the plants (for the identified NMPC)"):
            st.dataframe(result.identification.to_frame(), hide_index=True, key="cl_ident")
    c1, c2 = st.columns(2)
    with c1:
        csv_download("All trajectories (CSV)", pd.concat([t.to_frame() for t in trajs], ignore_index=True),
                     "closed_loop.csv", key="cl_csv")
    with c2:
        csv_download("Metrics (CSV)", metrics, "closed_loop_metrics.csv", key="cl_metrics_csv")
