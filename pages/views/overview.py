"""Overview: what the project is, its headline results for the sidebar's plant class, and where to start."""

import streamlit as st

import ctxctrl
from ctxctrl.apps.dashboard.results import committed_evaluation, floor_frame
from ctxctrl.apps.dashboard.text import metrics_help, perturbation_text
from pages import plant

cls = plant()
st.title("ctxctrl — one controller for a whole class of plants")
st.markdown(
    "An implementation of *One controller to rule them all* (L4DC 2025): a Transformer **contextual "
    "controller**, trained once on simulated members of a **plant class** (plants whose constants vary within "
    "a range), controls any member of the class zero-shot: it infers the plant from the closed loop's own "
    "history of errors and inputs, with no identification step. It is compared with an NMPC that knows each "
    "plant's constants as they are at the start (the *oracle*: it is not told of an unmeasured disturbance that "
    "changes them later, nor of the noise), an NMPC on identified constants and a PID tuned on the nominal "
    "plant.\n\n"
    f"**This class: {cls.title}.** Output {cls.output.title}, "
    + ("inputs " if len(cls.inputs) > 1 else "input ")
    + ", ".join(s.title for s in cls.inputs)
    + f", sample time {cls.ts:g} s, {len(cls.constants)} constants perturbed by {perturbation_text(cls)}, "
    f"set-points {cls.setpoint_range[0]:g}-{cls.setpoint_range[1]:g} {cls.output.unit}. Change the class in the "
    "sidebar.\n\n"
    "**Start here:** look at how different the class's plants are (Plants), then give a reference of your own and "
    "compare the controllers on it (Closed loop)."
)
LINKS = [  # (page, label, what it is for, icon): short labels, so that five fit one row uncut
    ("plants", "Plants", "how different the class's members are", "factory"),
    ("closed_loop", "Closed loop", "your own reference, controllers side by side", "sync"),
    ("benchmark", "Benchmark", "the paper's tests", "leaderboard"),
    ("training", "Training", "train a controller", "model_training"),
    ("live", "Live", "watch a serve loop", "sensors"),
]
for col, (page, label, what, icon) in zip(st.columns(len(LINKS)), LINKS):
    col.page_link(f"pages/views/{page}.py", label=label, help=what, icon=f":material/{icon}:")

st.subheader("Headline results")
committed = committed_evaluation(cls)
if committed is None:
    st.info(
        f"No committed evaluation of the {cls.name} yet (`ctxctrl evaluate --plant {cls.name}` writes one); "
        "run one on the Benchmark page."
    )
else:
    st.caption(
        f"Committed by `ctxctrl evaluate` in `{committed.where}/` (seed "
        f"{committed.args.get('seed', '–')}); the Benchmark page shows every section and can rerun them."
    )
    for section in ("noise-free", "paper"):
        if section in committed.sections:
            st.markdown(f"**{committed.title(section)}**")
            st.markdown(committed.sections[section])
            floor = floor_frame(cls, section)
            if floor is not None:
                st.caption(
                    "Each controller's M-RMSE median beside the NMPC oracle's, about the feed-through floor (below): "
                    "what is above it, and the share of the PID-to-oracle gap closed (negative: worse than the PID)."
                )
                shown = floor.copy()
                for c in floor.columns[1:]:  # three significant digits; "–" where a share does not apply
                    shown[c] = ["–" if v != v else f"{v:.3g}" for v in floor[c]]
                st.dataframe(shown, hide_index=True, key=f"overview_floor_{section}")
    st.caption(
        "Read each M-RMSE beside the NMPC oracle's: the reference model feeds each step of r through in its own "
        "sample, which no plant can follow, so that error is in every controller's score and the oracle's is "
        "about the floor itself (the same on every plant and horizon). The measure of what a controller learned "
        "is the share of the PID-to-oracle gap it closes; see *What the metrics mean*."
    )
with st.expander("What the metrics mean"):
    st.markdown(metrics_help(cls))
st.caption(f"ctxctrl {ctxctrl.__version__} · the sidebar's plant class, checkpoint and seed apply to every page.")
