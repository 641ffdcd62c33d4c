"""Benchmark: the paper's test protocol, a noise-free comparison and the robustness map, with their figures."""
import json

import streamlit as st

from ctxctrl import evaluate
from pages import checkpoint_path, csv_download, error, seed, solver_turn

PAPER, NOISE_FREE, ROBUSTNESS = ("paper protocol (noisy, one shared reference)",
                                 "noise-free comparison (a reference per plant)",
                                 "robustness map (error vs perturbation level)")
NOISE_SWEEP, LONG_RUN, DISTURBANCES = ("noise-level sweep (0-2 × the paper's noise)",
                                       "long run (a step every 2 min; drift and saturation)",
                                       "disturbance rejection (steps in F1, X1, T1, T200)")
EXTRA_NAMES = ("nmpc-oracle-10-ekf", "nmpc-id-10-ekf", "nmpc-oracle-10-of", "nmpc-id-10-of")

st.title("Benchmark")
st.markdown("The paper's test (Sec. 5.3): fresh plants of the ± 5 % class, process and measurement noise, "
            "one random step reference; or the same without noise, or across wider plant classes. "
            "NMPC runs one solve per plant and sample, so large runs take minutes.")

with st.form("bench_form"):
    experiment = st.radio("experiment", [PAPER, NOISE_FREE, ROBUSTNESS, NOISE_SWEEP, LONG_RUN, DISTURBANCES],
                          key="bench_experiment")
    c1, c2 = st.columns([3, 1])
    controllers = c1.multiselect("controllers (nmpc-<oracle|id>-<horizon>[-ekf|-of])",
                                 list(evaluate.CONTROLLER_NAMES) + list(EXTRA_NAMES),
                                 default=["contextual", "pid"] if checkpoint_path() else ["pid"],
                                 key="bench_controllers")
    n_plants = c2.number_input("plants (episodes)", 1, 200, 8, key="bench_n")
    levels = st.multiselect("robustness map: perturbation levels [± %]", [0, 5, 10, 15, 20, 25, 30, 40, 50],
                            default=[0, 5, 10, 20], key="bench_levels")
    c1, c2 = st.columns(2)
    long_s = c1.number_input("long run: length [s]", 240, 3600, 3600, 120, key="bench_long_s")
    dist_s = c2.number_input("disturbances: episode length [s]", 60, 1200, 600, 30, key="bench_dist_s")
    go = st.form_submit_button("Run benchmark", type="primary")

if go:
    if not controllers:
        st.error("Choose at least one controller.")
    elif experiment == ROBUSTNESS and not levels:
        st.error("Choose at least one perturbation level for the robustness map.")
    else:
        bar = st.progress(0.0, text="starting…")
        options = dict(seed=seed(), n_plants=int(n_plants), workers=1, contextual_path=checkpoint_path(),
                       progress=lambda f, msg: bar.progress(min(1.0, max(0.0, f)), text=msg))
        try:
            with solver_turn(controllers, bar):
                if experiment == PAPER:
                    result = evaluate.paper_protocol(controllers, **options)
                elif experiment == NOISE_FREE:
                    result = evaluate.noise_free_comparison(controllers, **options)
                elif experiment == ROBUSTNESS:
                    result = evaluate.robustness_map(controllers, levels=sorted(v / 100 for v in levels), **options)
                elif experiment == NOISE_SWEEP:
                    result = evaluate.noise_sweep(controllers, **options)
                elif experiment == LONG_RUN:
                    result = evaluate.long_run(controllers, length=int(long_s), **options)
                else:
                    result = evaluate.disturbance_rejection(controllers, length=int(dist_s), **options)
            st.session_state["bench_result"] = result
            bar.progress(1.0, text="done")
        except (ValueError, FileNotFoundError) as exc:
            error("Cannot run this benchmark", exc)

result = st.session_state.get("bench_result")
if result is None:
    st.info("Choose an experiment and press **Run benchmark**.")
    st.stop()
for note in result.notes:
    st.warning(note)
if isinstance(result, (evaluate.LongRunResult, evaluate.DisturbanceResult)):
    st.subheader(result.title)
    st.dataframe(result.summary_frame(), hide_index=True, key="bench_section_summary")
    figures = ({"M-RMSE per block": result.block_figure(), "inputs": result.input_figure()}
               if isinstance(result, evaluate.LongRunResult) else
               {"IAE": result.figure(), "responses": result.comparison.responses_figure()})
    for i, (name, fig) in enumerate(figures.items()):
        st.plotly_chart(fig, key=f"bench_section_fig{i}")
    if isinstance(result, evaluate.DisturbanceResult):
        st.markdown("undisturbed hold: steady offset per plant [%]")
        st.dataframe(result.hold_frame(), hide_index=True, key="bench_hold")
    csv_download("Per-episode metrics (CSV)", result.to_frame(), "benchmark_section_episodes.csv",
                 key="bench_section_csv")
elif isinstance(result, (evaluate.RobustnessResult, evaluate.NoiseSweepResult)):
    st.subheader(result.title)
    st.plotly_chart(result.figure(), key="bench_robustness")
    st.markdown("mean M-RMSE [%] per level")
    st.dataframe(result.summary_frame("mean"), hide_index=True, key="bench_rob_table")
    episodes = result.to_frame()
    csv_download("Per-episode metrics (CSV)", episodes, "robustness_episodes.csv", key="bench_rob_csv")
else:
    st.subheader(result.title)
    st.dataframe(result.summary_frame(), hide_index=True, key="bench_summary")
    if result.trajectories:
        tab_box, tab_band, tab_resp = st.tabs(["boxplots (Fig. 4)", "mean ± std bands (Fig. 6)",
                                               "responses (Fig. 5)"])
        with tab_box:
            metric = st.radio("metric", ["ε [%]", "M-RMSE [%]"], horizontal=True, key="bench_metric")
            st.plotly_chart(result.boxplot_figure(metric), key="bench_box")
        with tab_band:
            st.plotly_chart(result.band_figure(), key="bench_band")
        with tab_resp:
            st.plotly_chart(result.responses_figure(), key="bench_resp")
    if result.identification is not None:
        with st.expander("identification of the test plants"):
            st.plotly_chart(result.identification.figure(), key="bench_ident")
    c1, c2 = st.columns(2)
    with c1:
        csv_download("Per-episode metrics (CSV)", result.metrics_frame(), "benchmark_episodes.csv", key="bench_csv")
    with c2:
        csv_download("Summary (CSV)", result.summary_frame(), "benchmark_summary.csv", key="bench_sum_csv")
st.download_button("All results (JSON)", json.dumps(result.to_dict(), indent=1, ensure_ascii=False),
                   file_name="benchmark.json", mime="application/json", key="bench_json",
                   icon=":material/download:")
