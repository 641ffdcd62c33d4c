"""Benchmark: the paper's test protocol, a noise-free comparison and the robustness map, with their figures."""
import json

import streamlit as st

from ctxctrl import evaluate
from ctxctrl.names import display_name
from pages import (checkpoint_input, checkpoint_path, csv_download, dash_for_missing, download_name, error,
                   notify_when_done, out_of_range, remember, results_state, seed, show_figure, solver_turn,
                   valid_choice)

PAPER, NOISE_FREE, ROBUSTNESS = ("paper protocol (noisy, one shared reference)",
                                 "noise-free comparison (a reference per plant)",
                                 "robustness map (error vs perturbation level)")
NOISE_SWEEP, LONG_RUN, DISTURBANCES = ("noise-level sweep (0-2 × the paper's noise)",
                                       "long run (a step every 2 min; drift and saturation)",
                                       "disturbance rejection (steps in F1, X1, T1, T200)")
EXTRA_NAMES = ("nmpc-oracle-10-ekf", "nmpc-id-10-ekf", "nmpc-oracle-10-of", "nmpc-id-10-of")
OFFERED = list(evaluate.CONTROLLER_NAMES) + list(EXTRA_NAMES)
LEVELS = [0, 5, 10, 15, 20, 25, 30, 40, 50]
ss = st.session_state

st.title("Benchmark")
st.markdown("The paper's test (Sec. 5.3): fresh plants of the ± 5 % class, process and measurement noise, "
            "one random step reference; or the same without noise, or across wider plant classes. "
            "NMPC runs one solve per plant and sample, so large runs take minutes.")
remember(bench_experiment=PAPER, bench_controllers=["contextual", "pid"] if checkpoint_path() else ["pid"],
         bench_n=8, bench_levels=[0, 5, 10, 20], bench_metric="ε [%]", bench_long_s=3600, bench_dist_s=600)
valid_choice("bench_controllers", OFFERED, multi=True)

with st.form("bench_form"):
    st.radio("experiment", [PAPER, NOISE_FREE, ROBUSTNESS, NOISE_SWEEP, LONG_RUN, DISTURBANCES],
             key="bench_experiment")
    c1, c2 = st.columns([3, 1])
    c1.multiselect("controllers (N: the NMPC horizon; EKF / offset-free: its state estimator)", OFFERED,
                   key="bench_controllers", format_func=display_name)
    c2.number_input("plants (episodes, 1-200)", step=1, key="bench_n")
    st.multiselect("robustness map: perturbation levels [± %]", LEVELS, key="bench_levels")
    c1, c2 = st.columns(2)
    c1.number_input("long run: length [s] (240-3600)", step=120, key="bench_long_s")
    c2.number_input("disturbances: episode length [s] (60-1200)", step=30, key="bench_dist_s")
    go = st.form_submit_button("Run benchmark", type="primary")

experiment = ss.bench_experiment
inputs = {"experiment": experiment.split(" (")[0], "controllers": [display_name(c) for c in ss.bench_controllers],
          "plants": ss.bench_n, "seed": seed(),
          "levels [± %]": sorted(ss.bench_levels) if experiment == ROBUSTNESS else "–",
          "length [s]": {LONG_RUN: ss.bench_long_s, DISTURBANCES: ss.bench_dist_s}.get(experiment, "–"),
          "checkpoint": checkpoint_input() if "contextual" in ss.bench_controllers else "–"}
if go:
    bad = out_of_range([("the number of plants", ss.bench_n, 1, 200)]
                       + ([("the long run's length [s]", ss.bench_long_s, 240, 3600)] if experiment == LONG_RUN else [])
                       + ([("the disturbance episodes' length [s]", ss.bench_dist_s, 60, 1200)]
                          if experiment == DISTURBANCES else []))
    if not ss.bench_controllers:
        st.error("Choose at least one controller.")
    elif bad:
        st.error("**Not run:** " + "; ".join(bad) + ".")
    elif experiment == ROBUSTNESS and not ss.bench_levels:
        st.error("Choose at least one perturbation level for the robustness map.")
    else:
        bar = st.progress(0.0, text="starting…")
        controllers = list(ss.bench_controllers)
        options = dict(seed=seed(), n_plants=int(ss.bench_n), workers=1, contextual_path=checkpoint_path(),
                       progress=lambda f, msg: bar.progress(min(1.0, max(0.0, f)), text=msg))
        try:
            with solver_turn(controllers, bar):
                if experiment == PAPER:
                    result = evaluate.paper_protocol(controllers, **options)
                elif experiment == NOISE_FREE:
                    result = evaluate.noise_free_comparison(controllers, **options)
                elif experiment == ROBUSTNESS:
                    result = evaluate.robustness_map(controllers, levels=sorted(v / 100 for v in ss.bench_levels),
                                                     **options)
                elif experiment == NOISE_SWEEP:
                    result = evaluate.noise_sweep(controllers, **options)
                elif experiment == LONG_RUN:
                    result = evaluate.long_run(controllers, length=int(ss.bench_long_s), **options)
                else:
                    result = evaluate.disturbance_rejection(controllers, length=int(ss.bench_dist_s), **options)
            ss["bench_result"] = {"result": result, "inputs": inputs, "names": controllers}
            bar.progress(1.0, text="done")
            notify_when_done("Benchmark")
        except (ValueError, FileNotFoundError) as exc:
            error("Cannot run this benchmark", exc)

entry = ss.get("bench_result")
if entry is None:
    st.info("Choose an experiment and press **Run benchmark**.")
    st.stop()
result = entry["result"]
parts = (entry["inputs"]["experiment"].replace(" ", "-"), "+".join(entry["names"]), f"seed{entry['inputs']['seed']}")
results_state(entry, inputs)
for note in result.notes:
    st.warning(note)
if isinstance(result, (evaluate.LongRunResult, evaluate.DisturbanceResult)):
    st.subheader(result.title)
    st.dataframe(result.summary_frame(), hide_index=True, key="bench_section_summary", width="stretch")
    figures = ({"M-RMSE per block": result.block_figure(), "inputs": result.input_figure()}
               if isinstance(result, evaluate.LongRunResult) else
               {"IAE": result.figure(), "responses": result.comparison.responses_figure()})
    for i, fig in enumerate(figures.values()):
        show_figure(fig, key=f"bench_section_fig{i}")
    if isinstance(result, evaluate.DisturbanceResult):
        st.markdown("undisturbed hold: steady offset per plant [%]")
        st.dataframe(result.hold_frame(), hide_index=True, key="bench_hold", width="stretch")
    csv_download("Per-episode metrics (CSV)", result.to_frame(), download_name("benchmark_section_episodes", *parts),
                 key="bench_section_csv")
elif isinstance(result, (evaluate.RobustnessResult, evaluate.NoiseSweepResult)):
    st.subheader(result.title)
    show_figure(result.figure(), key="bench_robustness")
    st.markdown("mean M-RMSE [%] per level")
    st.dataframe(result.summary_frame("mean"), hide_index=True, key="bench_rob_table", width="stretch")
    csv_download("Per-episode metrics (CSV)", result.to_frame(), download_name("benchmark_robustness_episodes", *parts),
                 key="bench_rob_csv")
else:
    st.subheader(result.title)
    st.dataframe(dash_for_missing(result.summary_frame()), hide_index=True, key="bench_summary", width="stretch")
    if result.fits_switch_on():
        with st.expander("switch-on or tracking: where the error lies"):
            st.markdown("The episodes start at the nominal plant's steady state, from which a perturbed plant "
                        "drifts at once; only an NMPC that knows the plant's constants (oracle, identified) "
                        "can hold it from its first input. M-RMSE from a later start separates the tracking "
                        "from that switch-on.")
            st.dataframe(result.switch_on_frame(), hide_index=True, key="bench_switch_on", width="stretch")
    if result.trajectories:
        tab_box, tab_band, tab_resp = st.tabs(["boxplots (Fig. 4)", "mean ± std bands (Fig. 6)",
                                               "responses (Fig. 5)"])
        with tab_box:
            metric = st.radio("metric", ["ε [%]", "M-RMSE [%]"], horizontal=True, key="bench_metric")
            show_figure(result.boxplot_figure(metric), key="bench_box")
        with tab_band:
            show_figure(result.band_figure(), key="bench_band")
        with tab_resp:
            show_figure(result.responses_figure(), key="bench_resp")
    if result.identification is not None:
        with st.expander("identification of the test plants"):
            st.plotly_chart(result.identification.figure(), key="bench_ident")
    c1, c2 = st.columns(2)
    with c1:
        csv_download("Per-episode metrics (CSV)", result.metrics_frame(), download_name("benchmark_episodes", *parts),
                     key="bench_csv")
    with c2:
        csv_download("Summary (CSV)", result.summary_frame(), download_name("benchmark_summary", *parts),
                     key="bench_sum_csv")
st.download_button("All results (JSON)", json.dumps(result.to_dict(), indent=1, ensure_ascii=False),
                   file_name=download_name("benchmark", *parts, ext="json"), mime="application/json", key="bench_json",
                   icon=":material/download:")
