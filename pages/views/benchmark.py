"""Benchmark: the paper's test protocol, a noise-free comparison, the robustness map and the other sections of
``ctxctrl evaluate``, for the sidebar's plant class; it opens on the committed evaluation."""

import json

import streamlit as st

from ctxctrl.evaluation import evaluate
from ctxctrl.evaluation import experiments
from ctxctrl.controllers import registry
from ctxctrl.apps.dashboard.display import saturation_message
from ctxctrl.apps.dashboard.limits import (
    BENCHMARK_LIMITS,
    benchmark_controllers,
    benchmark_experiments,
    robustness_levels,
)
from ctxctrl.apps.dashboard.results import committed_evaluation
from ctxctrl.apps.dashboard.text import metrics_help
from ctxctrl.controllers.names import display_name
from ctxctrl.plants import DEFAULT
from ctxctrl.sim.trajectory import metric_column
from pages import (
    PERSIST,
    apply_scenario,
    checkpoint_input,
    checkpoint_label_of,
    checkpoint_path,
    class_checkpoints,
    csv_download,
    download_name,
    error,
    notify_when_done,
    out_of_range,
    plant,
    portable_path,
    remember,
    results_state,
    scenario_controls,
    scenario_refused,
    seed,
    show_figure,
    show_summary,
    solver_turn,
    take_scenario,
    valid_choice,
)

cls = plant()
p = 100 * cls.perturbation  # the class's perturbation level [± %]
PAPER, NOISE_FREE, ROBUSTNESS = (
    f"paper protocol (± {p:g} % plants, the class's noise, one shared reference)",
    "noise-free comparison (a reference per plant)",
    "robustness map (error vs perturbation level)",
)
NOISE_SWEEP, LONG_RUN, DISTURBANCES = (
    "noise-level sweep (0-2 × the class's noise)",
    "long run (a new step every few minutes; drift and saturation)",
    f"disturbance rejection (steps in {', '.join(cls.disturbances) or 'none'})",
)
SECTION_OF = {
    PAPER: "paper",
    NOISE_FREE: "noise-free",
    ROBUSTNESS: "robustness",
    NOISE_SWEEP: "noise-sweep",
    LONG_RUN: "long-run",
    DISTURBANCES: "disturbances",
}  # the experiment registry's sections
LABEL_OF = {s: label for label, s in SECTION_OF.items()}
EXPERIMENTS = [LABEL_OF[s] for s in benchmark_experiments(cls)]
FUNCTIONS = {label: experiments.get(s).function for label, s in SECTION_OF.items()}
OFFERED = benchmark_controllers()
LEVELS = robustness_levels(cls)  # [± %], multiples of the class's level
ts = cls.ts
SECONDS = int if float(ts).is_integer() else float  # the lengths' type [s]
N_RANGE = BENCHMARK_LIMITS["n"]  # plants of a run
LONG_RANGE = tuple(SECONDS(k * ts) for k in BENCHMARK_LIMITS["long_samples"])  # the long run's length [s]
DIST_RANGE = tuple(SECONDS(k * ts) for k in BENCHMARK_LIMITS["disturbance_samples"])  # disturbance episodes [s]
ss = st.session_state
CHECKPOINTS = class_checkpoints()  # {label: path}, as the sidebar offers them

scenario = take_scenario()  # a shared link or a loaded file, before the widgets
refused = []
if scenario:
    keys = dict(
        n=("bench_n", int),
        levels=("bench_levels", list),
        long_length=("bench_long_s", SECONDS),
        disturbance_length=("bench_dist_s", SECONDS),
        controllers=("bench_controllers", list),
    )
    refused = apply_scenario(scenario, keys, CHECKPOINTS, "bench_checkpoints")
    if "experiment" in scenario.values:
        ss["bench_experiment"] = LABEL_OF[scenario.values["experiment"]]

st.title("Benchmark")
st.markdown(
    f"The paper's test (Sec. 5.3) on the {cls.name}: fresh plants of the ± {p:g} % class, process and "
    "measurement noise, one random step reference; or the same without noise, or across wider plant "
    "classes. NMPC runs one solve per plant and sample, so large runs take minutes."
)
if not checkpoint_path():
    st.caption(f"No contextual controller of the {cls.name} is selected (sidebar): the PID and the NMPCs run.")
remember(
    bench_experiment=PAPER,
    bench_controllers=["contextual", "pid"] if checkpoint_path() else ["pid"],
    bench_n=8,
    bench_levels=[v for v in LEVELS if v in (0, p, 2 * p, 4 * p)],
    bench_metric="ε",
    bench_long_s=LONG_RANGE[1],
    bench_dist_s=SECONDS(600 * ts),
    bench_checkpoints=[],
)
scenario_refused(refused)
sidebar_label = checkpoint_label_of(checkpoint_path(), CHECKPOINTS) if checkpoint_path() else None
OTHER_CHECKPOINTS = [label for label in CHECKPOINTS if label != sidebar_label]
valid_choice("bench_checkpoints", OTHER_CHECKPOINTS, multi=True)
valid_choice("bench_experiment", EXPERIMENTS)
valid_choice("bench_controllers", [c for c in OFFERED if c != "contextual" or checkpoint_path()], multi=True)
valid_choice("bench_levels", LEVELS, multi=True)
valid_choice("bench_metric", ["ε", "M-RMSE"])

st.radio(
    "experiment", EXPERIMENTS, key="bench_experiment", persist_state=PERSIST
)  # outside the form: its fields follow it
experiment = ss.bench_experiment
with st.form("bench_form"):
    c1, c2 = st.columns([3, 1])
    c1.multiselect(
        "controllers (N: the NMPC horizon; EKF / offset-free: its state estimator)",
        [c for c in OFFERED if c != "contextual" or checkpoint_path()],
        key="bench_controllers",
        persist_state=PERSIST,
        format_func=display_name,
    )
    c2.number_input(f"plants (episodes, {N_RANGE[0]}-{N_RANGE[1]})", step=1, key="bench_n", persist_state=PERSIST)
    if OTHER_CHECKPOINTS:
        st.multiselect(
            "other checkpoints to compare (each one more contextual controller)",
            OTHER_CHECKPOINTS,
            key="bench_checkpoints",
            persist_state=PERSIST,
            help="Beside 'contextual' (the sidebar's checkpoint): each is shown as contextual (its folder).",
        )
    if experiment == ROBUSTNESS:
        st.multiselect("perturbation levels [± %]", LEVELS, key="bench_levels", persist_state=PERSIST)
    elif experiment == LONG_RUN:
        st.number_input(
            f"length [s] ({LONG_RANGE[0]:g}-{LONG_RANGE[1]:g})",
            value=None,
            step=SECONDS(120 * ts),
            format="%g",
            key="bench_long_s",
            persist_state=PERSIST,
        )
    elif experiment == DISTURBANCES:
        st.number_input(
            f"episode length [s] ({DIST_RANGE[0]:g}-{DIST_RANGE[1]:g})",
            value=None,
            step=SECONDS(30 * ts),
            format="%g",
            key="bench_dist_s",
            persist_state=PERSIST,
        )
    go = st.form_submit_button("Run benchmark", type="primary")

chosen = list(ss.bench_controllers) + [registry.contextual_name(CHECKPOINTS[label]) for label in ss.bench_checkpoints]
inputs = {
    "plant class": cls.name,
    "experiment": experiment.split(" (")[0],
    "controllers": [display_name(c) for c in chosen],
    "plants": ss.bench_n,
    "seed": seed(),
    "levels [± %]": sorted(ss.bench_levels) if experiment == ROBUSTNESS else "–",
    "length [s]": {LONG_RUN: ss.bench_long_s, DISTURBANCES: ss.bench_dist_s}.get(experiment, "–"),
    "checkpoint": checkpoint_input() if "contextual" in ss.bench_controllers else "–",
}
scenario_controls(
    "benchmark",
    {
        "plant": cls.name,
        "seed": seed(),
        "checkpoint": portable_path(checkpoint_path()) if checkpoint_path() else None,
        "experiment": SECTION_OF[experiment],
        "n": ss.bench_n,
        "levels": list(ss.bench_levels) if experiment == ROBUSTNESS else None,
        "long_length": ss.bench_long_s if experiment == LONG_RUN else None,
        "disturbance_length": ss.bench_dist_s if experiment == DISTURBANCES else None,
        "controllers": list(ss.bench_controllers),
        "checkpoints": [portable_path(CHECKPOINTS[label]) for label in ss.bench_checkpoints],
    },
    "bench",
    "The form's inputs (experiment and its fields, plants, controllers, checkpoints, seed); the address bar's "
    "link holds the same.",
)
if go:
    bad = out_of_range(
        [("the number of plants", ss.bench_n, *N_RANGE)]
        + ([("the long run's length [s]", ss.bench_long_s, *LONG_RANGE)] if experiment == LONG_RUN else [])
        + (
            [("the disturbance episodes' length [s]", ss.bench_dist_s, *DIST_RANGE)]
            if experiment == DISTURBANCES
            else []
        )
    )
    if not chosen:
        st.error("Choose at least one controller.")
    elif bad:
        st.error("**Not run:** " + "; ".join(bad) + ".")
    elif experiment == ROBUSTNESS and not ss.bench_levels:
        st.error("Choose at least one perturbation level for the robustness map.")
    else:
        bar = st.progress(0.0, text="starting…")
        controllers = chosen
        options = dict(
            seed=seed(),
            n_plants=int(ss.bench_n),
            workers=1,
            contextual_path=checkpoint_path(),
            progress=lambda f, msg: bar.progress(min(1.0, max(0.0, f)), text=msg),
            plant=cls,
        )
        try:
            with solver_turn(controllers, bar):
                own = {
                    ROBUSTNESS: {"levels": sorted(v / 100 for v in ss.bench_levels)},
                    LONG_RUN: {"length": int(round(ss.bench_long_s / ts))},
                    DISTURBANCES: {"length": int(round(ss.bench_dist_s / ts))},
                }.get(experiment, {})
                result = FUNCTIONS[experiment](controllers, **own, **options)
            ss["bench_result"] = {"result": result, "inputs": inputs, "names": controllers}
            bar.progress(1.0, text="done")
            notify_when_done("Benchmark")
        except (ValueError, FileNotFoundError) as exc:
            error("Cannot run this benchmark", exc)

entry = ss.get("bench_result")
if entry is None:
    committed = committed_evaluation(cls)
    if committed is None:
        st.info(f"No committed evaluation of the {cls.name} yet: choose an experiment and press **Run benchmark**.")
        st.stop()
    st.subheader("The committed evaluation")
    st.caption(
        f"`ctxctrl evaluate` wrote these tables to `{committed.where}/` (seed "
        f"{committed.args.get('seed', '–')}); choose an experiment above and press **Run benchmark** to run "
        "your own. The README lists the targets and where they are missed."
    )
    tabs = st.tabs([committed.title(k).split(" (")[0] for k in committed.sections])
    for tab, (section, markdown) in zip(tabs, committed.sections.items()):
        with tab:
            st.markdown(markdown)
    with st.expander("What the metrics mean"):
        st.markdown(metrics_help(cls))
    st.stop()
result = entry["result"]
made = entry["inputs"]
scenario = {**made, "controller names": entry["names"]}
parts = (
    made.get("plant class", DEFAULT),
    made["experiment"].replace(" ", "-"),
    f"{made['plants']}plants",
    "+".join(display_name(n).replace(" ", "-") if "@" in n else n for n in entry["names"]),
    f"seed{made['seed']}",
)
results_state(entry, inputs)
committed = committed_evaluation(cls)
section = next((s for label, s in SECTION_OF.items() if label.split(" (")[0] == made["experiment"]), None)
if committed is not None and section in committed.sections:  # the committed run of the same section, beside it
    with st.expander(
        f"Beside your run: the committed results of {committed.title(section)[0].lower()}"
        f"{committed.title(section)[1:]}, `{committed.where}/`, seed {committed.args.get('seed', '–')}",
        expanded=True,
        icon=":material/compare:",
    ):
        st.markdown(committed.sections[section])
with st.popover("What the metrics mean", icon=":material/help:"):
    st.markdown(metrics_help(cls))
for note in result.notes:
    st.warning(note)
if isinstance(result, (evaluate.LongRunResult, evaluate.DisturbanceResult)):
    st.subheader(result.title)
    st.dataframe(result.summary_frame(), hide_index=True, key="bench_section_summary", width="stretch")
    figures = experiments.for_result(result).figures(result)
    for i, fig in enumerate(figures.values()):
        show_figure(fig, key=f"bench_section_fig{i}")
    if isinstance(result, evaluate.DisturbanceResult):
        st.markdown("undisturbed hold: steady offset per plant [%]")
        st.dataframe(result.hold_frame(), hide_index=True, key="bench_hold", width="stretch")
    csv_download(
        "Per-episode metrics (CSV)",
        result.to_frame(),
        download_name("benchmark_section_episodes", *parts, scenario=scenario),
        key="bench_section_csv",
        scenario=scenario,
    )
elif isinstance(result, (evaluate.RobustnessResult, evaluate.NoiseSweepResult)):
    st.subheader(result.title)
    show_figure(result.figure(), key="bench_robustness")
    st.markdown(f"median M-RMSE [{cls.output.unit}] per level (as plotted; a diverged episode counts as inf)")
    st.dataframe(result.summary_frame("median"), hide_index=True, key="bench_rob_table", width="stretch")
    csv_download(
        "Per-episode metrics (CSV)",
        result.to_frame(),
        download_name("benchmark_robustness_episodes", *parts, scenario=scenario),
        key="bench_rob_csv",
        scenario=scenario,
    )
else:
    st.subheader(result.title)
    saturated = saturation_message(list(result.trajectories.values()))
    if saturated:
        st.warning(saturated, icon=":material/warning:")
    show_summary(result.summary_frame(), key="bench_summary")
    if result.fits_switch_on():
        with st.expander("switch-on or tracking: where the error lies"):
            st.markdown(
                "The episodes start at the nominal plant's steady state, from which a perturbed plant "
                "drifts at once; only an NMPC that knows the plant's constants (oracle, identified) "
                "can hold it from its first input. M-RMSE from a later start separates the tracking "
                "from that switch-on."
            )
            st.dataframe(result.switch_on_frame(), hide_index=True, key="bench_switch_on", width="stretch")
    if result.trajectories:
        tab_box, tab_band, tab_resp = st.tabs(["boxplots (Fig. 4)", "mean ± std bands (Fig. 6)", "responses (Fig. 5)"])
        with tab_box:
            metric = st.radio(
                "metric",
                ["ε", "M-RMSE"],
                horizontal=True,
                key="bench_metric",
                persist_state=PERSIST,
                format_func=lambda m: metric_column(m, cls),
            )
            show_figure(result.boxplot_figure(metric_column(metric, cls)), key="bench_box")
        with tab_band:
            show_figure(result.band_figure(), key="bench_band")
        with tab_resp:
            show_figure(result.responses_figure(), key="bench_resp")
    if result.identification is not None:
        with st.expander("identification of the test plants"):
            st.plotly_chart(result.identification.figure(), key="bench_ident")
    c1, c2 = st.columns(2)
    with c1:
        csv_download(
            "Per-episode metrics (CSV)",
            result.metrics_frame(),
            download_name("benchmark_episodes", *parts, scenario=scenario),
            key="bench_csv",
            scenario=scenario,
        )
    with c2:
        csv_download(
            "Summary (CSV)",
            result.summary_frame(),
            download_name("benchmark_summary", *parts, scenario=scenario),
            key="bench_sum_csv",
            scenario=scenario,
        )
st.download_button(
    "All results (JSON)",
    json.dumps({"scenario": scenario, **result.to_dict()}, indent=1, ensure_ascii=False, default=str),
    file_name=download_name("benchmark", *parts, scenario=scenario, ext="json"),
    mime="application/json",
    key="bench_json",
    icon=":material/download:",
)
