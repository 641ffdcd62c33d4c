"""Plants: sample evaporators of the class and see their open-loop responses (the paper's Fig. 3).

The constants table has every plant's 19 values; the CSV of the responses also holds P2.
"""
import numpy as np
import pandas as pd
import streamlit as st

import ctxctrl
from ctxctrl.plant import MAX_PERTURBATION, PARAMETERS
from ctxctrl.reproduce import fig3_figure
from pages import (csv_download, download_name, editor_data, editor_result, error, out_of_range, remember,
                   results_state, seed, show_figure)

NOMINAL_INPUT = ctxctrl.paper_initial_conditions().u_prev[0]  # (P100 kPa, F200 kg/min) holding the nominal plant
MAX_LEVEL = 100 * MAX_PERTURBATION  # [± %]
OVERRIDES = pd.DataFrame({"constant": [p.name for p in PARAMETERS], "unit": [p.unit for p in PARAMETERS],
                          "meaning": [p.meaning for p in PARAMETERS], "nominal": [p.nominal for p in PARAMETERS],
                          "level [± %]": [None] * len(PARAMETERS)}).astype({"level [± %]": "float"})

st.title("Plants")
st.markdown("Each evaporator of the class has its 19 constants drawn uniformly within ± the perturbation "
            "level of their nominal values (the paper: ± 5 %). All start at X2 = 25 %, P2 = 49.743 kPa and get "
            "the same constant input: the spread of the responses is the spread of the class.")
remember(plants_level=5.0, plants_n=10, plants_seed=None, plants_p100=float(round(NOMINAL_INPUT[0], 3)),
         plants_f200=float(round(NOMINAL_INPUT[1], 3)), plants_duration=100, plants_show_dev=False)

with st.form("plants_form"):
    c1, c2, c3 = st.columns(3)
    c1.slider("perturbation level [± %]", 0.0, MAX_LEVEL, step=0.5, key="plants_level",
              help="Half-width of the uniform perturbation of every constant; the paper trains and tests at 5 %.")
    c2.number_input("number of plants (1-100)", step=1, key="plants_n")
    c3.number_input("seed (empty: the sidebar's)", step=1, value=None, key="plants_seed")
    c4, c5, c6 = st.columns(3)
    c4.number_input("input P100 [kPa] (0-400)", step=1.0, format="%.3f", key="plants_p100")
    c5.number_input("input F200 [kg/min] (0-400)", step=1.0, format="%.3f", key="plants_f200")
    c6.number_input("duration [s] (2-2000)", step=1, key="plants_duration")
    with st.expander("Per-constant override (empty: the level above)"):
        edited = st.data_editor(
            editor_data("plants_overrides", OVERRIDES), key="plants_overrides", hide_index=True,
            disabled=["constant", "unit", "meaning", "nominal"],
            column_config={"level [± %]": st.column_config.NumberColumn(step=0.5, format="%.1f")})
        editor_result("plants_overrides", edited)
    submitted = st.form_submit_button("Sample plants", type="primary")

ss = st.session_state
overrides = {row["constant"]: float(row["level [± %]"]) for _, row in edited.iterrows()
             if pd.notna(row["level [± %]"])}
used_seed = seed() if ss.plants_seed is None else ss.plants_seed
inputs = {"level [± %]": ss.plants_level, "plants": ss.plants_n, "seed": used_seed, "P100 [kPa]": ss.plants_p100,
          "F200 [kg/min]": ss.plants_f200, "duration [s]": ss.plants_duration, "overrides [± %]": overrides}

if submitted:
    bad = out_of_range([("the number of plants", ss.plants_n, 1, 100), ("P100 [kPa]", ss.plants_p100, 0, 400),
                        ("F200 [kg/min]", ss.plants_f200, 0, 400), ("the duration [s]", ss.plants_duration, 2, 2000),
                        ("the seed", used_seed, 0, 2**31 - 1)]
                       + [(f"the level of {k} [± %]", v, 0, MAX_LEVEL) for k, v in overrides.items()])
    if bad:
        st.error("**Not sampled:** " + "; ".join(bad) + ".")
    else:
        try:
            plants = ctxctrl.sample_plants(int(ss.plants_n), ss.plants_level / 100, seed=int(used_seed),
                                           levels={k: v / 100 for k, v in overrides.items()})
            traj = ctxctrl.open_loop(plants, np.tile([ss.plants_p100, ss.plants_f200], (int(ss.plants_duration), 1)),
                                     name="open loop")
        except ValueError as exc:
            error("Cannot sample these plants", exc)
        else:
            extra = ", own levels for " + ", ".join(f"{k} ± {v:g} %" for k, v in overrides.items()) if overrides else ""
            ss["sampled_plants"] = {
                "plants": plants, "trajectory": traj, "inputs": inputs,
                "label": f"{len(plants)} plants at ± {ss.plants_level:g} %{extra}, seed {used_seed}",
                "input": (float(ss.plants_p100), float(ss.plants_f200))}

entry = ss.get("sampled_plants")
if entry is None:
    st.info("Choose the settings above and press **Sample plants**.")
else:
    traj, plants = entry["trajectory"], entry["plants"]
    p100_used, f200_used = entry["input"]
    results_state(entry, inputs)
    fig = fig3_figure(traj)
    fig.update_layout(title=f"{entry['label']}: X2 in open loop, P100 = {p100_used:g} kPa, F200 = {f200_used:g} kg/min")
    show_figure(fig, key="plants_chart")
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
    made = entry.get("inputs", {})
    name_parts = (f"{len(plants)}plants", f"pm{made.get('level [± %]', 0):g}pct", f"seed{made.get('seed', '')}")
    responses = traj.to_frame().rename(columns={"episode": "plant"})
    c1, c2 = st.columns(2)
    with c1:
        csv_download("Constants (CSV)", frame, download_name("plants_constants", *name_parts), key="plants_csv")
    with c2:
        csv_download("Open-loop responses (CSV)", responses, download_name("plants_open_loop", *name_parts),
                     key="plants_traj_csv")
