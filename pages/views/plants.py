"""Plants: sample members of the sidebar's plant class and see their open-loop responses (the paper's Fig. 3).

The constants table has every plant's values; the CSV of the responses also holds every state.
"""

import numpy as np
import pandas as pd
import streamlit as st

from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS
from ctxctrl.plants import MAX_PERTURBATION
from ctxctrl.evaluation.reproduce import fig3_figure
from ctxctrl.sim.simulate import open_loop
from pages import (
    PERSIST,
    csv_download,
    download_name,
    editor_data,
    editor_result,
    error,
    out_of_range,
    plant,
    remember,
    results_state,
    seed,
    show_figure,
)

MAX_LEVEL = 100 * MAX_PERTURBATION  # [± %]
MAX_SAMPLES = 2000  #: longest open-loop response [samples]
PLANTS_RANGE = CLOSED_LOOP_LIMITS["n"]  #: the Closed loop page's: it runs these plants ("previously sampled")
ss = st.session_state
cls = plant()
ts = cls.ts
TS_STEP = int(ts) if float(ts).is_integer() else ts  #: the duration's step [s] (whole seconds where the sample time is)


def _input_key(sig) -> str:
    return f"plants_input_{sig.name}"


def _own_level(c) -> float | None:
    """A constant's default level [± %] where it differs from the class's one level, else None."""
    return None if c.perturbation is None or c.perturbation == cls.perturbation else 100 * c.perturbation


OVERRIDES = pd.DataFrame(
    {
        "constant": list(cls.constant_names),
        "unit": [c.unit for c in cls.constants],
        "meaning": [c.meaning for c in cls.constants],
        "nominal": [c.nominal for c in cls.constants],
        "level [± %]": [_own_level(c) for c in cls.constants],
    }
).astype({"level [± %]": "float"})
x0 = ", ".join(f"{s.name} = {v:.5g} {s.unit}" for s, v in zip(cls.states, cls.x0))

st.title("Plants")
st.markdown(
    f"Each member of the class ({cls.title}) has its {len(cls.constants)} constants drawn uniformly within "
    f"± the perturbation level of their nominal values (the class's default: ± {100 * cls.perturbation:g} %"
    + (
        ", some constants their own level, listed in the override table"
        if OVERRIDES["level [± %]"].notna().any()
        else ""
    )
    + f"). All start at {x0} and get the same constant input: the spread of the responses is "
    "the spread of the class."
)
remember(
    plants_level=100 * cls.perturbation,
    plants_n=10,
    plants_seed=None,
    plants_duration=100 * TS_STEP,
    plants_show_dev=False,
    **{_input_key(s): float(round(v, 3)) for s, v in zip(cls.inputs, cls.u0)},
)

with st.form("plants_form"):
    c1, c2, c3 = st.columns(3)
    c1.slider(
        "perturbation level [± %]",
        0.0,
        MAX_LEVEL,
        step=0.5 if cls.perturbation >= 0.01 else 0.1,
        format="%g",  # 5, not 5.00
        key="plants_level",
        persist_state=PERSIST,
        help="Half-width of the uniform perturbation of every constant without its own "
        f"level; the class's default is ± {100 * cls.perturbation:g} %.",
    )
    c2.number_input(
        f"number of plants ({PLANTS_RANGE[0]}-{PLANTS_RANGE[1]})", step=1, key="plants_n", persist_state=PERSIST
    )
    c3.number_input("seed (empty: the sidebar's)", step=1, value=None, key="plants_seed", persist_state=PERSIST)
    cols = st.columns(len(cls.inputs) + 1)
    for col, sig in zip(cols, cls.inputs):
        col.number_input(
            f"input {sig.column} ({sig.low:g}-{sig.high:g})",
            step=sig.scale / 100,
            format="%.3f",
            key=_input_key(sig),
            help=f"{sig.label}; default: the input holding the nominal plant at its start",
        )
    cols[-1].number_input(
        f"duration [s] ({2 * ts:g}-{MAX_SAMPLES * ts:g}, a multiple of {ts:g} s)",
        value=None,  # an emptied box is empty, not 0
        step=ts,
        format="%g",  # 100, not 100.00
        key="plants_duration",
        persist_state=PERSIST,
    )
    with st.expander("Per-constant override (empty: the level above)"):
        edited = st.data_editor(
            editor_data("plants_overrides", OVERRIDES),
            key="plants_overrides",
            hide_index=True,
            disabled=["constant", "unit", "meaning", "nominal"],
            column_config={"level [± %]": st.column_config.NumberColumn(step=0.1, format="%.1f")},
        )
        editor_result("plants_overrides", edited)
    submitted = st.form_submit_button("Sample plants", type="primary")

overrides = {row["constant"]: float(row["level [± %]"]) for _, row in edited.iterrows() if pd.notna(row["level [± %]"])}
used_seed = seed() if ss.plants_seed is None else ss.plants_seed
held = [ss[_input_key(s)] for s in cls.inputs]
inputs = {
    "plant class": cls.name,
    "level [± %]": ss.plants_level,
    "plants": ss.plants_n,
    "seed": used_seed,
    **{s.column: v for s, v in zip(cls.inputs, held)},
    "duration [s]": ss.plants_duration,
    "overrides [± %]": overrides,
}

if submitted:
    duration = ss.plants_duration
    bad = out_of_range(
        [("the number of plants", ss.plants_n, *PLANTS_RANGE)]
        + [(s.column, v, s.low, s.high) for s, v in zip(cls.inputs, held)]
        + [("the duration [s]", duration, 2 * ts, MAX_SAMPLES * ts), ("the seed", used_seed, 0, 2**31 - 1)]
        + [(f"the level of {k} [± %]", v, 0, MAX_LEVEL) for k, v in overrides.items()]
    )
    if not bad and isinstance(duration, (int, float)) and abs(duration / ts - round(duration / ts)) > 1e-9:
        bad.append(f"the duration [s] must be a multiple of the sample time {ts:g} s; got {duration:g}")
    if bad:
        st.error("**Not sampled:** " + "; ".join(bad) + ".")
    else:
        try:
            plants = cls.sample_plants(
                int(ss.plants_n),
                ss.plants_level / 100,
                seed=int(used_seed),
                levels={k: v / 100 for k, v in overrides.items()},
            )
            traj = open_loop(plants, np.tile(held, (int(round(duration / ts)), 1)), name="open loop")
        except ValueError as exc:
            error("Cannot sample these plants", exc)
        else:
            extra = ", own levels for " + ", ".join(f"{k} ± {v:g} %" for k, v in overrides.items()) if overrides else ""
            ss["sampled_plants"] = {
                "plants": plants,
                "trajectory": traj,
                "inputs": inputs,
                "label": f"{len(plants)} plants at ± {ss.plants_level:g} %{extra}, seed {used_seed}",
                "input": tuple(float(v) for v in held),
            }

entry = ss.get("sampled_plants")
if entry is None:
    st.info("Choose the settings above and press **Sample plants**.")
else:
    traj, plants = entry["trajectory"], entry["plants"]
    held_used = ", ".join(f"{s.name} = {v:g} {s.unit}" for s, v in zip(cls.inputs, entry["input"]))
    results_state(entry, inputs)
    fig = fig3_figure(traj)
    fig.update_layout(title=f"{entry['label']}: {cls.output.name} in open loop, {held_used}")
    show_figure(fig, key="plants_chart")
    if traj.diverged.any():
        left = np.nonzero(traj.diverged)[0]
        st.warning(
            ("Plant " if len(left) == 1 else "Plants ")
            + ", ".join(map(str, left))
            + " left the physical range (their curves stop there)."
        )
    st.subheader("Constants of the sampled plants")
    show_dev = st.toggle("show deviation from nominal [%]", key="plants_show_dev", persist_state=PERSIST)
    frame = plants.to_frame().reset_index()
    if show_dev:
        dev = pd.DataFrame(plants.relative_deviation() * 100, columns=[f"{n} [%]" for n in cls.constant_names])
        st.dataframe(dev.round(2), hide_index=True, key="plants_dev_table")
    else:
        st.dataframe(frame, hide_index=True, key="plants_table")
    st.caption("The Closed loop page can run controllers on these plants (\"previously sampled\").")
    made = entry.get("inputs", {})
    name_parts = (
        cls.name,
        f"{len(plants)}plants",
        f"pm{made.get('level [± %]', 0):g}pct",
        f"seed{made.get('seed', '')}",
    )
    responses = traj.to_frame()  # "episode" = plant, as on the Closed loop page
    c1, c2 = st.columns(2)
    with c1:
        csv_download(
            "Constants (CSV)",
            frame,
            download_name("plants_constants", *name_parts, scenario=made),
            key="plants_csv",
            scenario=made,
        )
    with c2:
        csv_download(
            "Open-loop responses (CSV)",
            responses,
            download_name("plants_open_loop", *name_parts, scenario=made),
            key="plants_traj_csv",
            scenario=made,
        )
