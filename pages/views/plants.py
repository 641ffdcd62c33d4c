"""Plants: sample evaporators of the class and see their open-loop responses (the paper's Fig. 3).

The constants table has every plant's 19 values; the CSV of the responses also holds P2.
"""
import numpy as np
import pandas as pd
import streamlit as st

import ctxctrl
from ctxctrl.plant import MAX_PERTURBATION, PARAMETERS
from ctxctrl.reproduce import fig3_figure
from pages import csv_download, error, seed

NOMINAL_INPUT = ctxctrl.paper_initial_conditions().u_prev[0]  # (P100 kPa, F200 kg/min) holding the nominal plant

st.title("Plants")
st.markdown("Each evaporator of the class has its 19 constants drawn uniformly within ± the perturbation "
            "level of their nominal values (the paper: ± 5 %). All start at X2 = 25 %, P2 = 49.743 kPa and get "
            "the same constant input: the spread of the responses is the spread of the class.")


def sample(n: int, level_pct: float, overrides: dict, plant_seed: int) -> ctxctrl.PlantBatch:
    """Plants with ``level_pct`` on every constant except those in ``overrides`` (name -> level %).

    With no override this is exactly ``sample_plants(n, level, seed)``; an override rescales that
    constant's draw to its own half-width.
    """
    levels = np.array([overrides.get(p.name, level_pct) for p in PARAMETERS]) / 100.0
    top = float(levels.max())
    if top == 0:
        return ctxctrl.nominal_plant(n)
    drawn = ctxctrl.sample_plants(n, perturbation=top, seed=plant_seed)
    return ctxctrl.PlantBatch(ctxctrl.NOMINAL * (1.0 + drawn.relative_deviation() * (levels / top)))


with st.form("plants_form"):
    c1, c2, c3 = st.columns(3)
    level = c1.slider("perturbation level [± %]", 0.0, 100 * MAX_PERTURBATION, 5.0, 0.5, key="plants_level",
                      help="Half-width of the uniform perturbation of every constant; the paper trains and "
                           "tests at 5 %.")
    n_plants = c2.number_input("number of plants", 1, 100, 10, key="plants_n")
    plant_seed = c3.number_input("seed (empty: the sidebar's)", 0, 2**31 - 1, value=None, key="plants_seed")
    c4, c5, c6 = st.columns(3)
    p100 = c4.number_input("input P100 [kPa]", 0.0, 400.0, float(round(NOMINAL_INPUT[0], 3)), key="plants_p100")
    f200 = c5.number_input("input F200 [kg/min]", 0.0, 400.0, float(round(NOMINAL_INPUT[1], 3)), key="plants_f200")
    duration = c6.number_input("duration [s]", 2, 2000, 100, key="plants_duration")
    with st.expander("Per-constant override (empty: the level above)"):
        table = pd.DataFrame({"constant": [p.name for p in PARAMETERS], "unit": [p.unit for p in PARAMETERS],
                              "meaning": [p.meaning for p in PARAMETERS],
                              "nominal": [p.nominal for p in PARAMETERS],
                              "level [± %]": [None] * len(PARAMETERS)}).astype({"level [± %]": "float"})
        edited = st.data_editor(
            table, key="plants_overrides", hide_index=True, disabled=["constant", "unit", "meaning", "nominal"],
            column_config={"level [± %]": st.column_config.NumberColumn(min_value=0.0, max_value=100 * MAX_PERTURBATION,
                                                                       step=0.5, format="%.1f")})
    submitted = st.form_submit_button("Sample plants", type="primary")

if submitted:
    overrides = {row["constant"]: float(row["level [± %]"]) for _, row in edited.iterrows()
                 if pd.notna(row["level [± %]"])}
    bad = {k: v for k, v in overrides.items() if not 0 <= v <= 100 * MAX_PERTURBATION}
    used_seed = seed() if plant_seed is None else int(plant_seed)
    if bad:
        st.error(f"Per-constant levels must lie in [0, {100 * MAX_PERTURBATION:g}] %; change {bad}.")
    else:
        try:
            plants = sample(int(n_plants), float(level), overrides, used_seed)
            traj = ctxctrl.open_loop(plants, np.tile([p100, f200], (int(duration), 1)),
                                     name="open loop")
        except ValueError as exc:
            error("Cannot sample these plants", exc)
        else:
            extra = f", overrides {overrides}" if overrides else ""
            st.session_state["sampled_plants"] = {
                "plants": plants, "trajectory": traj,
                "label": f"{len(plants)} plants at ± {level:g} %{extra}, seed {used_seed}",
                "input": (float(p100), float(f200))}

entry = st.session_state.get("sampled_plants")
if entry is None:
    st.info("Choose the settings above and press **Sample plants**.")
else:
    traj, plants = entry["trajectory"], entry["plants"]
    p100_used, f200_used = entry["input"]
    fig = fig3_figure(traj)
    fig.update_layout(title=f"{entry['label']}: X2 in open loop, P100 = {p100_used:g} kPa, F200 = {f200_used:g} kg/min")
    st.plotly_chart(fig, key="plants_chart")
    if traj.diverged.any():
        st.warning(f"Plants {np.nonzero(traj.diverged)[0].tolist()} left their physical range "
                   "(their curves stop there).")
    st.subheader("Constants of the sampled plants")
    show_dev = st.toggle("show deviation from nominal [%]", key="plants_show_dev")
    frame = plants.to_frame().reset_index()
    if show_dev:
        dev = pd.DataFrame(plants.relative_deviation() * 100, columns=[f"{p.name} [%]" for p in PARAMETERS])
        st.dataframe(dev.round(2), key="plants_dev_table")
    else:
        st.dataframe(frame, hide_index=True, key="plants_table")
    st.caption("The Closed loop page can run controllers on these plants (\"previously sampled\").")
    c1, c2 = st.columns(2)
    with c1:
        csv_download("Constants (CSV)", frame, "plants.csv", key="plants_csv")
    with c2:
        csv_download("Open-loop responses (CSV)", traj.to_frame(), "open_loop.csv", key="plants_traj_csv")
