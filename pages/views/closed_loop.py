"""Closed loop: edit a step reference, pick plants and noise, run controllers side by side (the sidebar's class)."""

import pandas as pd
import streamlit as st

from ctxctrl.evaluation import comparison
from ctxctrl.apps.dashboard.display import episode_styles, saturation_frame, saturation_message
from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS, PLANT_KINDS, default_steps
from ctxctrl.apps.dashboard.text import metrics_help, squared
from ctxctrl.sim.disturbances import TABLE_COLUMNS, schedule_from_table
from ctxctrl.controllers import registry
from ctxctrl.controllers.names import display_name, kind_labels
from ctxctrl.plants import MAX_PERTURBATION, Noise
from ctxctrl.sim.references import preview_figure, step_reference_from_rows
from ctxctrl.sim.trajectory import comparison_figure
from pages import (
    PERSIST,
    checkpoint_input,
    checkpoint_label_of,
    checkpoint_path,
    class_checkpoints,
    apply_scenario,
    csv_download,
    dash_for_missing,
    download_name,
    editor_data,
    editor_result,
    error,
    notify_when_done,
    out_of_range,
    plant,
    portable_path,
    previous_plants,
    remember,
    results_state,
    seed,
    set_editor,
    show_figure,
    show_summary,
    solver_turn,
    scenario_controls,
    scenario_refused,
    take_scenario,
    valid_choice,
)

cls = plant()
ts, unit, y_name = cls.ts, cls.output.unit, cls.output.name
TS_STEP = int(ts) if float(ts).is_integer() else ts  #: the length's step [s]
LEVEL = f"level [{unit}]"
DEFAULT_STEPS = pd.DataFrame(default_steps(cls), columns=["time [s]", LEVEL])
NO_DISTURBANCES = pd.DataFrame(
    {
        "time [s]": pd.Series([], dtype=float),
        "constant": pd.Series([], dtype=str),
        "change": pd.Series([], dtype=float),
        "kind": pd.Series([], dtype=str),
        "ramp [s]": pd.Series([], dtype=float),
    }
)
MAX_SAMPLES = CLOSED_LOOP_LIMITS["samples"][1]  #: longest episode [samples]
MAX_PLANTS, MAX_HORIZON = CLOSED_LOOP_LIMITS["n"][1], CLOSED_LOOP_LIMITS["horizon"][1]
KINDS = ["nominal plant", "sampled at a chosen perturbation", "previously sampled (Plants page)"]
CONTROLLER_KINDS = [k.kind for k in registry.kinds() if k.example is not None]  # the registry's labels show them
PER_STATE_NOISE = isinstance(cls.noise.process_var, tuple)  # one process variance per state (else one for all)
PVAR_KEYS = [f"cl_pvar_{s.name}" for s in cls.states] if PER_STATE_NOISE else ["cl_pvar"]
PVAR_DEFAULTS = list(cls.noise.process_var) if PER_STATE_NOISE else [cls.noise.process_var]
ss = st.session_state
CHECKPOINTS = class_checkpoints()  # {label: path}: the class's checkpoints, as the sidebar offers them


def apply_page_scenario(reading) -> list[str]:
    """Put a scenario's valid fields into the page's inputs (before its widgets); returns what was refused."""
    whole = type(TS_STEP)
    keys = dict(
        length=("cl_length", whole),
        level=("cl_level", float),
        n=("cl_n", int),
        pick=("cl_pick", str),
        noise=("cl_noise", bool),
        mvar=("cl_mvar", float),
        controllers=("cl_controllers", list),
        horizon=("cl_horizon", int),
        ekf=("cl_ekf", bool),
    )
    errors = apply_scenario(reading, keys, CHECKPOINTS, "cl_checkpoints")
    v = reading.values
    if "plants" in v:
        ss["cl_plant_kind"] = KINDS[PLANT_KINDS.index(v["plants"])]
    for key, value in zip(PVAR_KEYS, v.get("pvar", ())):
        ss[key] = float(value)
    if "steps" in v:
        set_editor("cl_steps", pd.DataFrame(v["steps"], columns=DEFAULT_STEPS.columns))
    if "disturbances" in v:
        set_editor("cl_disturbances", pd.DataFrame(v["disturbances"], columns=list(TABLE_COLUMNS)))
    return errors


scenario = take_scenario()
refused = apply_page_scenario(scenario) if scenario else []

st.title("Closed loop")
st.markdown(
    f"Give a step reference r; every controller must make {cls.output.title} follow the reference "
    f"model's output y_d = M r. The controllers run on the same plants of the class ({cls.title}) with "
    "the same noise."
)
remember(
    cl_length=100 * TS_STEP,
    cl_plant_kind=KINDS[0],
    cl_level=100 * cls.perturbation,
    cl_n=4,
    cl_pick="all",
    cl_noise=False,
    cl_mvar=cls.noise.measurement_var,
    cl_controllers=["contextual", "pid"],
    cl_checkpoints=[],
    cl_horizon=10,
    cl_ekf=False,
    **dict(zip(PVAR_KEYS, PVAR_DEFAULTS)),
)

scenario_refused(refused)

# ------------------------------------------------------------------------------------------ reference
st.subheader("1 · Step reference")
c_ed, c_prev = st.columns([1, 2])
with c_ed:
    st.number_input(
        f"episode length [s] ({2 * ts:g}-{MAX_SAMPLES * ts:g}, a multiple of {ts:g} s)",
        value=None,  # an emptied box is empty (None, refused as such), not 0
        step=TS_STEP,
        format="%g",  # 200, not 200.00
        key="cl_length",
        persist_state=PERSIST,
    )
    steps = st.data_editor(
        editor_data("cl_steps", DEFAULT_STEPS),
        num_rows="dynamic",
        key="cl_steps",
        hide_index=True,
        column_config={
            "time [s]": st.column_config.NumberColumn(step=TS_STEP, format="%g"),
            LEVEL: st.column_config.NumberColumn(format="%.4g"),
        },
    )
    editor_result("cl_steps", steps)
    st.caption(
        f"Times in seconds, multiples of the sample time {ts:g} s; levels in {unit} (the class's set-points: "
        f"{cls.setpoint_range[0]:g}-{cls.setpoint_range[1]:g})."
    )

reference = n_samples = None
with c_prev:
    bad_length = out_of_range([("the episode length [s]", ss.cl_length, 2 * ts, MAX_SAMPLES * ts)])
    if not bad_length and abs(ss.cl_length / ts - round(ss.cl_length / ts)) > 1e-9:
        bad_length = [f"the episode length [s] must be a multiple of the sample time {ts:g} s; got {ss.cl_length:g}"]
    if bad_length:
        st.error(f"**Fix the episode length:** {bad_length[0]}.")
    else:
        n_samples = int(round(ss.cl_length / ts))
        try:
            reference = step_reference_from_rows(zip(steps["time [s]"], steps[LEVEL]), n_samples, plant=cls)
        except (ValueError, TypeError, KeyError) as exc:
            error("Fix the step reference", exc)
        else:
            show_figure(preview_figure(reference, plant=cls), key="cl_preview")
            low, high = cls.setpoint_range
            outside = [f"{v:g}" for v in steps[LEVEL].dropna() if not low <= v <= high]
            if outside:
                st.warning(
                    f"Level{'s' if len(outside) > 1 else ''} {', '.join(outside)} {unit} "
                    f"{'lie' if len(outside) > 1 else 'lies'} outside the class's set-point range {low:g}-{high:g} "
                    f"{unit} (inside the physical range, so it runs): the controllers were trained and tuned for "
                    "that range only.",
                    icon=":material/warning:",
                )

DISTURBANCE_CONSTANTS = list(cls.disturbances) + [c for c in cls.constant_names if c not in cls.disturbances]
with st.expander("Unmeasured disturbances (changes of the plant's constants; the controllers are not told)"):
    st.caption(
        f"Rows of time [s], constant (the class's disturbances first: {', '.join(cls.disturbances) or 'none'}), "
        "change (kind relative: 0.1 = +10 %; kind value: the new value in the constant's unit) and ramp [s] "
        f"(0: a step); times are multiples of {ts:g} s."
    )
    # the table starts from "cl_disturbance_rows" when a session set one (a preset), else empty
    dist_rows = st.data_editor(
        editor_data("cl_disturbances", ss.get("cl_disturbance_rows", NO_DISTURBANCES)),
        num_rows="dynamic",
        key="cl_disturbances",
        hide_index=True,
        column_config={
            "constant": st.column_config.SelectboxColumn(options=DISTURBANCE_CONSTANTS),
            "kind": st.column_config.SelectboxColumn(options=["relative", "value"]),
            "change": st.column_config.NumberColumn(format="%.4g"),
        },
    )
    editor_result("cl_disturbances", dist_rows)
disturbances, ready = None, reference is not None  # ready: the reference and the disturbances are valid
if reference is not None:
    try:
        disturbances = schedule_from_table(dist_rows.to_dict(orient="records"), n_samples, plant=cls)
    except (ValueError, TypeError) as exc:
        error("Fix the disturbances", exc)
        ready = False  # nothing runs until the table is fixed

# ------------------------------------------------------------------------------------------ plants etc.
st.subheader("2 · Plants, noise and controllers")
previous = previous_plants()
kind = st.radio("plants", KINDS, horizontal=True, key="cl_plant_kind", persist_state=PERSIST)
checkpoint = checkpoint_path()
available = [k for k in CONTROLLER_KINDS if k != "contextual" or checkpoint]
valid_choice("cl_controllers", available, multi=True)
sidebar_label = checkpoint_label_of(checkpoint, CHECKPOINTS) if checkpoint else None
OTHER_CHECKPOINTS = [label for label in CHECKPOINTS if label != sidebar_label]
valid_choice("cl_checkpoints", OTHER_CHECKPOINTS, multi=True)
if not checkpoint:
    st.caption(f"The contextual controller needs a checkpoint of the {cls.name} (sidebar); none is available yet.")

with st.form("cl_form"):
    if kind == KINDS[1]:
        c1, c2 = st.columns(2)
        c1.slider(
            "perturbation level [± %]",
            0.0,
            100 * MAX_PERTURBATION,
            step=0.5 if cls.perturbation >= 0.01 else 0.1,
            format="%g",
            key="cl_level",
            persist_state=PERSIST,
            help=f"The class's default is ± {100 * cls.perturbation:g} %; constants with a "
            "level of their own (see Plants) are scaled alike.",
        )
        c2.number_input(f"number of plants (1-{MAX_PLANTS})", step=1, key="cl_n", persist_state=PERSIST)
    elif kind == KINDS[2]:
        if previous is None:
            st.warning("No plants sampled in this session yet: sample some on the Plants page first.")
        else:
            options = ["all"] + [f"plant {i}" for i in range(len(previous[0]))]
            valid_choice("cl_pick", options)
            st.selectbox(f"which of the {previous[1]}", options, key="cl_pick", persist_state=PERSIST)
    cols = st.columns(2 + len(PVAR_KEYS))
    cols[0].toggle(
        "noise",
        key="cl_noise",
        persist_state=PERSIST,
        help="The class's test noise (the defaults): process noise on the state "
        "every sample, measurement noise on the measured output.",
    )
    for col, k, default, sig in zip(cols[1:], PVAR_KEYS, PVAR_DEFAULTS, cls.states):
        what = (
            f"{sig.name} [{squared(sig.unit)}]"
            if PER_STATE_NOISE
            else "[" + ", ".join(squared(s.unit) for s in cls.states) + "]"
        )
        col.number_input(
            f"process noise variance {what} (0-{100 * default:g})",
            step=default / 2,
            format="%.3g",
            key=k,
            persist_state=PERSIST,
        )
    cols[-1].number_input(
        f"measurement noise variance [{squared(unit)}] (0-{100 * cls.noise.measurement_var:g})",
        step=cls.noise.measurement_var / 2,
        format="%.3g",
        key="cl_mvar",
        persist_state=PERSIST,
    )
    c1, c2 = st.columns([3, 1])
    c1.multiselect(
        "controllers to compare", available, key="cl_controllers", persist_state=PERSIST, format_func=kind_labels().get
    )
    c2.number_input(
        f"NMPC horizon N [samples] (1-{MAX_HORIZON})",
        step=1,
        key="cl_horizon",
        persist_state=PERSIST,
        help="The paper uses 5 and 10; a longer horizon looks further ahead and takes longer per solve.",
    )
    if OTHER_CHECKPOINTS:
        st.multiselect(
            "other checkpoints to compare (each one more contextual controller)",
            OTHER_CHECKPOINTS,
            key="cl_checkpoints",
            persist_state=PERSIST,
            help="Beside 'contextual' (the sidebar's checkpoint): each is shown as contextual (its folder), in "
            "its own colour, in the chart, the tables and the CSVs.",
        )
    st.toggle(
        "NMPC state from an EKF on the measured output (off: the true state, as in the paper)",
        key="cl_ekf",
        persist_state=PERSIST,
    )
    run = st.form_submit_button("Run comparison", type="primary", disabled=not ready)


def controller_names() -> list[str]:
    """The form's choice as names of :func:`ctxctrl.controllers.registry.make_controller`."""
    return [registry.kind(k).example(int(ss.cl_horizon)) for k in ss.cl_controllers] + [
        registry.contextual_name(CHECKPOINTS[label]) for label in ss.cl_checkpoints if label in CHECKPOINTS
    ]


def chosen_plants():
    """The PlantBatch of the form's choice and its description (raises ValueError to show)."""
    if kind == KINDS[0]:
        return cls.nominal_plant(), "nominal plant"
    if kind == KINDS[1]:
        scale = ss.cl_level / (100 * cls.perturbation) if cls.perturbation else 0.0
        levels = {
            c: min(MAX_PERTURBATION, float(v) * scale) for c, v in zip(cls.constant_names, cls.perturbation_levels)
        }
        return (
            cls.sample_plants(int(ss.cl_n), ss.cl_level / 100, seed=seed(), levels=levels),
            f"{int(ss.cl_n)} plants at ± {ss.cl_level:g} %, seed {seed()}",
        )
    if previous is None:
        raise ValueError(
            "there are no previously sampled plants: sample some on the Plants page, or choose another kind of plants"
        )
    if ss.cl_pick == "all":
        return previous
    return previous[0][int(ss.cl_pick.split()[1])], f"{ss.cl_pick} of the {previous[1]}"


def process_var():
    """The form's process noise variance: one number, or one per state."""
    values = [ss[k] for k in PVAR_KEYS]
    return tuple(values) if PER_STATE_NOISE else values[0]


def noise_label() -> str:
    """The noise as results and CSV headers name it: each variance with its signal and unit."""
    if not ss.cl_noise:
        return "off"
    if PER_STATE_NOISE:
        process = [f"process {s.name} {v:g} {squared(s.unit)}" for s, v in zip(cls.states, process_var())]
    else:
        process = [f"process (every state) {process_var():g}"]
    return ", ".join([*process, f"measurement {y_name} {ss.cl_mvar:g} {squared(unit)}"])


def current_inputs() -> dict:
    """What the results below depend on, as the form holds it now."""
    plants = {
        KINDS[0]: "nominal",
        KINDS[1]: f"{ss.cl_n} at ± {ss.cl_level:g} %",
        KINDS[2]: f"{ss.cl_pick} of the {previous[1]}" if previous else "none sampled",
    }[kind]
    uses_nmpc = any(k.startswith("nmpc") for k in ss.cl_controllers)
    return {
        "plant class": cls.name,
        "reference": None if reference is None else tuple(map(tuple, steps.dropna(how="all").values.tolist())),
        "length [s]": ss.cl_length,
        "plants": plants,
        "seed": seed(),
        "noise": noise_label(),
        "disturbances": tuple(map(tuple, dist_rows.dropna(how="all").values.tolist())) or "none",
        "controllers": [display_name(n, ekf=ss.cl_ekf) for n in controller_names()],
        "NMPC state": ("EKF" if ss.cl_ekf else "true") if uses_nmpc else "–",
        "checkpoint": checkpoint_input() if "contextual" in ss.cl_controllers else "–",
        "other checkpoints": [checkpoint_input(CHECKPOINTS[label]) for label in ss.cl_checkpoints] or "none",
    }


def current_scenario() -> dict:
    """The page's inputs as a scenario (:mod:`ctxctrl.apps.dashboard.scenario`): the URL and the scenario file
    hold it."""
    return {
        "plant": cls.name,
        "seed": seed(),
        "checkpoint": portable_path(checkpoint) if checkpoint else None,
        "length": ss.cl_length,
        "steps": steps.dropna(how="all").values.tolist(),
        "disturbances": dist_rows.dropna(how="all").values.tolist(),
        "plants": PLANT_KINDS[KINDS.index(kind)],
        "level": ss.cl_level,
        "n": ss.cl_n,
        "pick": ss.cl_pick,
        "noise": ss.cl_noise,
        "pvar": [ss[k] for k in PVAR_KEYS],
        "mvar": ss.cl_mvar,
        "controllers": list(ss.cl_controllers),
        "checkpoints": [portable_path(CHECKPOINTS[label]) for label in ss.cl_checkpoints],
        "horizon": ss.cl_horizon,
        "ekf": ss.cl_ekf,
    }


scenario_controls(
    "closed_loop",
    current_scenario(),
    "cl",
    "The page's inputs (reference, disturbances, plants, noise, controllers, checkpoints, seed); the address "
    "bar's link holds the same.",
)


if run:
    bad = out_of_range(
        [
            (f"the process noise variance{' of ' + k.split('_')[-1] if PER_STATE_NOISE else ''}", ss[k], 0, 100 * d)
            for k, d in zip(PVAR_KEYS, PVAR_DEFAULTS)
        ]
        + [
            ("the measurement noise variance", ss.cl_mvar, 0, 100 * cls.noise.measurement_var),
            ("the NMPC horizon", ss.cl_horizon, *CLOSED_LOOP_LIMITS["horizon"]),
        ]
        + ([("the number of plants", ss.cl_n, *CLOSED_LOOP_LIMITS["n"])] if kind == KINDS[1] else [])
    )
    if not controller_names():
        st.error("Choose at least one controller to compare.")
    elif bad:
        st.error("**Not run:** " + "; ".join(bad) + ".")
    else:
        try:
            plants, label = chosen_plants()
            noise = Noise(process_var(), ss.cl_mvar) if ss.cl_noise else Noise()
            names = controller_names()
            inputs = current_inputs()
            bar = st.progress(0.0, text="starting…")
            with solver_turn(names, bar):
                # workers=1: NMPC solves in this process (never fork the server); the lock serialises IPOPT
                result = comparison.compare(
                    names,
                    plants,
                    reference,
                    noise=noise,
                    seed=seed(),
                    workers=1,
                    contextual_path=checkpoint,
                    title="closed loop",
                    disturbances=disturbances if len(disturbances) else None,
                    nmpc_options={"state_estimate": "ekf" if ss.cl_ekf else "true"},
                    progress=lambda f, msg: bar.progress(min(1.0, f), text=msg),
                )
            bar.progress(1.0, text="done")
            n_dist = len(disturbances)
            ss["cl_results"] = {
                "result": result,
                "inputs": inputs,
                "names": names,
                "label": label
                + (", noisy" if ss.cl_noise else ", noise-free")
                + (f", {n_dist} disturbance{'s' if n_dist > 1 else ''}" if n_dist else ""),
                "plants_word": {
                    KINDS[0]: "nominal",
                    KINDS[1]: f"{int(ss.cl_n)}plants-pm{ss.cl_level:g}pct",
                    KINDS[2]: "sampled-" + str(ss.cl_pick),
                }[kind],
                "n_disturbances": n_dist,
                "disturbance_times": sorted({float(c.time_s) for c in disturbances.changes}),
            }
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
        episodes = st.multiselect(
            "episodes (plants) to plot", list(range(n_ep)), max_selections=8, key="cl_episodes", persist_state=PERSIST
        )
        if not episodes:
            st.info("No episode chosen: showing episode 0. Choose the episodes (plants) to plot above.")
            episodes = [0]
    shown = ", ".join(map(str, episodes))
    fig = comparison_figure(
        trajs, episodes=episodes, title=f"episode{'s' if len(episodes) > 1 else ''} {shown} of {n_ep}"
    )
    episode_styles(fig, trajs, episodes)
    for t_s in entry.get("disturbance_times", ()):  # the moments the plant's constants change
        fig.add_vline(x=t_s, line=dict(color="#7f7f7f", dash="dashdot", width=1))
    show_figure(fig, key="cl_chart")
    if len(episodes) > 1:
        st.caption("Line styles tell the episodes (plants) apart: solid, dashed, dotted … in the legend's order.")
    if entry.get("disturbance_times"):
        st.caption(
            "Dash-dotted grey lines: the disturbances' start times ("
            + ", ".join(f"{t:g} s" for t in entry["disturbance_times"])
            + ")."
        )
    saturated = saturation_message(trajs)
    if saturated:
        st.warning(saturated, icon=":material/warning:")
    summary = result.summary_frame()
    sat = saturation_frame(trajs)[["controller", "saturated samples", "episodes saturated"]]
    summary = summary.merge(sat, on="controller", how="left")
    show_summary(summary, key="cl_summary")
    st.caption(
        "time per step: the controller's wall time per sample and episode; noise-free, the PID and the "
        "contextual controller run all episodes in one call, so theirs is shared among them. "
        "Infeasible solves: – for controllers that solve no optimisation (PID, contextual)."
    )
    with st.popover("What the metrics mean", icon=":material/help:"):
        st.markdown(metrics_help(cls))
    if summary["diverged"].sum():
        st.warning("Some episodes left the plant's physical range and were stopped (their M-RMSE is inf).")
    metrics = result.metrics_frame()
    with st.expander("per-episode metrics"):
        st.dataframe(dash_for_missing(metrics), hide_index=True, key="cl_metrics")
    if result.identification is not None:
        with st.expander("identification of the plants (for the identified NMPC)"):
            st.dataframe(result.identification.to_frame(), hide_index=True, key="cl_ident")
    made = entry.get("inputs", {})
    scenario = {**made, "controller names": entry.get("names", [])}
    noise_word = "noise-free" if made.get("noise", "off") == "off" else "noisy"
    parts = (
        cls.name,
        entry.get("plants_word", "plants"),
        noise_word,
        f"{entry.get('n_disturbances', 0)}dist" if entry.get("n_disturbances") else "",
        "+".join(entry.get("names", [])),
        f"seed{made.get('seed', '')}",
    )
    c1, c2 = st.columns(2)
    with c1:
        csv_download(
            "All trajectories (CSV)",
            pd.concat([t.to_frame() for t in trajs], ignore_index=True),
            download_name("closed_loop_trajectories", *parts, scenario=scenario),
            key="cl_csv",
            scenario=scenario,
        )
    with c2:
        csv_download(
            "Metrics (CSV)",
            metrics,
            download_name("closed_loop_metrics", *parts, scenario=scenario),
            key="cl_metrics_csv",
            scenario=scenario,
        )
    st.caption(
        "Each CSV starts with its scenario (plant class, reference, plants, noise, disturbances, controllers, "
        "checkpoint, seed) as `# key: value` lines; `pandas.read_csv(path, comment=\"#\")` reads the table."
    )
