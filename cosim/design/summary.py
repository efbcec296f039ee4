"""``cosim design``: everything the study computes before any simulation runs.

Nominal selection by nu-gap (the whole table), Glover-McFarlane margins for the three weights,
PI reduction beside the published gains, the adapted-controller error for a sample estimate,
the nine pre-compensators of the published PIs, and the published PIs' robust stability on
every plant of the file (:mod:`cosim.design.robustness`).  ``--json PATH`` writes the summary
(``models/design.json`` is exactly that file for the shipped inputs).

JSON keys (the contract other tools read, plus ``pi_published`` and ``pi_margin``): ``nominal_index`` (1-based),
``nugap_max`` (per candidate), ``margins`` ``{f,m,s: {eps_max, b_shaped, b}}``, ``pi`` (as
reduced here), ``precompensators`` ``{f,m,s: {"2","5","8": {k, b, a}}}`` (for the published PIs
on G0), ``pi_published``, ``pi_margin`` ``{f,m,s: b(G0, C)}`` of the published PIs (negative
feedback; an estimate guard rejects estimates whose nu-gap to G0 exceeds their minimum),
``pi_fit``, ``plants`` ``{file, sha256, nominal, identified}`` (the plant file's name and the
SHA-256 of its bytes, the plants' names in the file's order: ``nugap_max[i]`` is
``identified[i]``'s), ``robust_stability`` (the published PIs on every plant:
:func:`robust_stability_document`) and ``robust_stability_pi`` (the reduced PIs, ``pi``, alike).  Floats are rounded to 10 significant digits (reduced PI gains to 6: an optimiser's result is
not meaningful beyond that), so the file is the same bytes on every run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from cosim.errors import UserError

__all__ = [
    "DesignSummary", "FLOAT_DIGITS", "PI_DIGITS", "compute_design_summary", "format_tables",
    "reduced_unstable_messages", "robust_stability_document", "robustness_findings",
    "robustness_messages", "summary_document", "summary_json",
]

FLOAT_DIGITS = 10
PI_DIGITS = 6


@dataclass(frozen=True)
class DesignSummary:
    """All results of ``cosim design`` (see :func:`compute_design_summary`)."""

    plants: object
    inputs: object
    selection: object
    nugap_to_nominal: tuple[float, ...]
    designs: dict
    reductions: dict
    pi_margin: dict
    estimate_index: int
    adapted: dict
    precompensators: dict
    """The study's continuous design (Table 1, in design.json): {character: {f_hz: (k, b)}}."""
    precompensators_sampled: dict
    """The same on the sampled loop at T (direct coupling), as the loop runs them by default."""
    published_fit: dict
    """The reduction's measure for the published PI on the same K: {character: fit}."""
    gamma_factor: float
    seed: int
    robustness: tuple = ()
    """The published PIs on the nominal and on each identified plant
    (:func:`cosim.design.robustness.check_bank`)."""
    robustness_reduced: tuple = ()
    """The same for the reduced PIs (``pi``): the bank a scenario's ``control.design_file`` of
    this design runs."""


def _shaping_error(plants, inputs, character, exc) -> UserError:
    return UserError(
        f"{inputs.source}: [weights.{character}] with the nominal plant of {plants.source}: "
        f"[nominal] ({plants.nominal.name}): {exc}"
    )


def compute_design_summary(
    plants, inputs, *, gamma_factor: float | None = None, seed: int = 0,
    estimate_index: int | None = None
) -> DesignSummary:
    """Run the whole design.

    Parameters
    ----------
    plants : cosim.plant.data.PlantSet
    inputs : cosim.design.inputs.DesignInputs
    gamma_factor : float, optional
        Loop-shaping level ``gamma / gamma_min`` (default
        :data:`cosim.design.loopshaping.DEFAULT_GAMMA_FACTOR`).
    seed : int
        Seed of the PI reduction.
    estimate_index : int, optional
        1-based identified plant used as the sample estimate of the adaptation; default the
        identified plant farthest (in nu-gap) from G0.

    Raises
    ------
    UserError
        A weight that makes the shaped plant unstabilisable or ill-posed (names both files).
    """
    import control

    from cosim.design.adaptation import adapt_controller
    from cosim.design.gap import nugap, select_nominal
    from cosim.design.hinf import stability_margin
    from cosim.design.loopshaping import (DEFAULT_GAMMA_FACTOR, GammaError, ShapingError,
                                          design_loop_shaping)
    from cosim.design.precompensator import design_precompensator
    from cosim.design.reduction import pi_step_fit, reduce_to_pi
    from cosim.design.robustness import check_bank

    if gamma_factor is None:
        gamma_factor = DEFAULT_GAMMA_FACTOR

    g0 = plants.nominal
    selection = select_nominal(plants.identified)
    to_nominal = tuple(nugap(g, g0) for g in plants.identified)
    if estimate_index is None:
        estimate_index = max(range(len(to_nominal)), key=lambda i: to_nominal[i]) + 1
    estimate = plants.by_index(estimate_index)
    designs, reductions, margins, adapted, pre, published_fit = {}, {}, {}, {}, {}, {}
    pre_sampled = {}
    for character, weight in inputs.weights.items():
        try:
            designs[character] = design_loop_shaping(g0, weight, gamma_factor)
        except ShapingError as exc:
            raise _shaping_error(plants, inputs, character, exc) from None
        except GammaError as exc:  # gamma_factor so close to 1 that gamma rounds to gamma_min
            raise UserError(f"--gamma-factor {gamma_factor!r}: {exc} (expected a factor that "
                            "takes gamma clear of gamma_min, e.g. 1.001)") from None
        reductions[character] = reduce_to_pi(g0, designs[character].controller, seed=seed)
        published = inputs.published_pi[character]
        published_fit[character] = pi_step_fit(g0, designs[character].controller, published.kp,
                                               published.ki)
    for character, pi in inputs.published_pi.items():
        margins[character] = stability_margin(g0, control.tf([pi.kp, pi.ki], [1.0, 0.0]))
        adapted[character] = adapt_controller(pi.kp, pi.ki, g0, estimate, inputs.sample_time_s)
        pre[character] = {
            f_hz: design_precompensator(g0, pi.kp, pi.ki, f_hz, inputs.precompensator_pole_rad_s)
            for f_hz in inputs.design_frequencies_hz
        }
        pre_sampled[character] = {
            f_hz: design_precompensator(g0, pi.kp, pi.ki, f_hz, inputs.precompensator_pole_rad_s,
                                        design="sampled", sample_time_s=inputs.sample_time_s)
            for f_hz in inputs.design_frequencies_hz
        }
    return DesignSummary(
        plants=plants,
        inputs=inputs,
        selection=selection,
        nugap_to_nominal=to_nominal,
        designs=designs,
        reductions=reductions,
        pi_margin=margins,
        estimate_index=estimate_index,
        adapted=adapted,
        precompensators=pre,
        precompensators_sampled=pre_sampled,
        published_fit=published_fit,
        gamma_factor=gamma_factor,
        seed=seed,
        robustness=check_bank(plants, to_nominal, inputs.published_pi, margins,
                              inputs.sample_time_s),
        robustness_reduced=check_bank(plants, to_nominal, reductions, {
            c: stability_margin(g0, control.tf([r.kp, r.ki], [1.0, 0.0]))
            for c, r in reductions.items()}, inputs.sample_time_s),
    )


def _r(value: float, digits: int = FLOAT_DIGITS) -> float:
    """Round to ``digits`` significant digits."""
    return float(f"{float(value):.{digits}g}")


def _int_if_integral(value: float):
    """``10000.0`` -> ``10000`` (as the contract writes the pre-compensator pole)."""
    value = _r(value)
    return int(value) if value.is_integer() and abs(value) < 1e15 else value


def _hz_key(f_hz: float) -> str:
    return f"{f_hz:g}"


def summary_document(summary: DesignSummary) -> dict:
    """The JSON document of ``cosim design --json`` (the contract's keys, plus three).

    ``pi_fit`` holds the PI reduction's measure (RMS step difference / step, see
    :mod:`cosim.design.reduction`) of the reduced PI and of the published PI on the same K.
    """
    pole = summary.inputs.precompensator_pole_rad_s
    return {
        "nominal_index": summary.selection.index_1based,
        "nugap_max": [_r(v) for v in summary.selection.row_max],
        "margins": {
            c: {"eps_max": _r(d.eps_max), "b_shaped": _r(d.b_shaped), "b": _r(d.b)}
            for c, d in summary.designs.items()
        },
        "pi": {
            c: {"kp": _r(r.kp, PI_DIGITS), "ki": _r(r.ki, PI_DIGITS)}
            for c, r in summary.reductions.items()
        },
        "precompensators": {
            c: {_hz_key(f): {"k": _r(k), "b": _r(b), "a": _int_if_integral(pole)} for f, (k, b) in by_f.items()}
            for c, by_f in summary.precompensators.items()
        },
        "pi_published": {
            c: {"kp": _r(p.kp), "ki": _r(p.ki)} for c, p in summary.inputs.published_pi.items()
        },
        "pi_margin": {c: _r(b) for c, b in summary.pi_margin.items()},
        "pi_fit": {
            c: {"reduced": _r(r.fit_rms_rel, PI_DIGITS),
                "published": _r(summary.published_fit[c], PI_DIGITS)}
            for c, r in summary.reductions.items()
        },
        "plants": plants_document(summary.plants),
        "robust_stability": robust_stability_document(summary),
        "robust_stability_pi": robust_stability_document(summary, summary.robustness_reduced),
    }


def plants_document(plants) -> dict:
    """``{file, sha256, nominal, identified}``: the plant file's name (not its folder) and the
    SHA-256 of its bytes, the nominal's name and the identified plants' names in order."""
    return {
        "file": plants.source.name,
        "sha256": plants.source_sha256,
        "nominal": plants.nominal.name,
        "identified": [g.name for g in plants.identified],
    }


def robustness_findings(summary: DesignSummary, robustness: tuple | None = None
                        ) -> tuple[list, list]:
    """``(unstable, uncovered)``: lists of ``(plant, characters)`` where a published PI does not
    stabilise the plant (continuous or sampled at T), and where the nu-gap guarantee does not
    cover it (nu-gap(G0, G) >= b(G0, C)), in the file's order."""
    robustness = summary.robustness if robustness is None else robustness
    unstable = [(r, r.unstable()) for r in robustness if r.unstable()]
    uncovered = [(r, r.uncovered()) for r in robustness if r.uncovered()]
    return unstable, uncovered


def robust_stability_document(summary: DesignSummary, robustness: tuple | None = None) -> dict:
    """The ``robust_stability`` key of design.json (of ``robustness``, default the published
    PIs'; ``robust_stability_pi``: the reduced PIs', ``summary.robustness_reduced``).

    ``sample_time_s`` and ``coupling`` of the sampled loop; ``stable`` (every published PI
    stabilises every plant, continuous and sampled); ``by_plant`` ``{name: {nominal,
    nugap_to_nominal, f/m/s: {covered, b, max_real_pole_rad_s, max_pole_radius_sampled,
    stable}}}`` (the nominal first; ``covered``: nu-gap(G0, G) < ``pi_margin``, ``b`` = b(G, C));
    ``unstable`` and ``outside_guarantee``: lists of ``{plant, controllers}``.
    """
    robustness = summary.robustness if robustness is None else robustness
    unstable, uncovered = robustness_findings(summary, robustness)
    return {
        "sample_time_s": _r(summary.inputs.sample_time_s),
        "coupling": "direct",
        "stable": not unstable,
        "by_plant": {
            r.name: {
                "nominal": r.is_nominal,
                "nugap_to_nominal": _r(r.nugap_to_nominal),
                **{c: {"covered": loop.covered, "b": _r(loop.margin),
                       "max_real_pole_rad_s": _r(loop.max_real_pole_rad_s),
                       "max_pole_radius_sampled": _r(loop.max_pole_radius_sampled),
                       "stable": loop.stable}
                   for c, loop in r.loops.items()},
            }
            for r in robustness
        },
        "unstable": [{"plant": r.name, "controllers": cs} for r, cs in unstable],
        "outside_guarantee": [{"plant": r.name, "controllers": cs} for r, cs in uncovered],
    }


def summary_json(summary: DesignSummary) -> str:
    """The document as text: two-space indent, key order as built, trailing newline."""
    return json.dumps(summary_document(summary), indent=2) + "\n"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = "  ".join(h.rjust(w) for h, w in zip(header, widths))
    rule = "  ".join("-" * w for w in widths)
    body = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join([line, rule, *body])


def _nominal_phrase(plants) -> str:
    """``the published G0`` for the study's nominal (the shipped one), else the nominal's own
    name and file."""
    from cosim.plant.data import load_plant_set

    if plants.nominal == load_plant_set().nominal:
        return f"the published {plants.nominal.name}"
    return f"the nominal {plants.nominal.name} of {plants.source.name} ([nominal])"


def format_tables(summary: DesignSummary) -> str:
    """Readable tables of the whole design (the text ``cosim design`` prints)."""
    from cosim.design.inputs import CHARACTER_NAMES

    plants, inputs = summary.plants, summary.inputs
    names = [g.name for g in plants.identified]
    g0 = plants.nominal.name
    sel = summary.selection
    out = [f"Nominal selection (Vinnicombe nu-gap, {plants.source.name})", ""]
    rows = [
        [names[i], *(f"{v:.5f}" for v in sel.table[i]), f"{sel.row_max[i]:.6f}", f"{summary.nugap_to_nominal[i]:.6f}"]
        for i in range(len(names))
    ]
    out.append(_table(["", *names, "max", f"to {plants.nominal.name}"], rows))
    best = names[sel.index_1based - 1]
    out += [
        "",
        f"Selected nominal: {best} (smallest largest gap, {sel.row_max[sel.index_1based - 1]:.6f}); "
        f"designs use {_nominal_phrase(plants)}.",
        "",
        f"Loop shaping (Glover-McFarlane, gamma = {summary.gamma_factor:g} gamma_min; "
        f"b = b({g0}, K), negative feedback)",
        "",
    ]
    rows = [
        [
            f"{c} ({CHARACTER_NAMES[c]})",
            f"{d.eps_max:.6f}",
            f"{1 / d.gamma:.6f}",
            f"{d.b_shaped:.6f}",
            f"{d.b:.6f}",
            str(d.controller_order),
        ]
        for c, d in summary.designs.items()
    ]
    out.append(_table(["weight", "eps_max", "1/gamma", "b(Gs,Kbar)", f"b({g0},K)", "order K"], rows))
    out += ["", f"PI reduction (differential evolution, seed {summary.seed}): minimise the fit = "
            f"RMS over 0.5 s of the PI's closed-loop unit-step response on {g0} minus K's", ""]
    rows = []
    for c, r in summary.reductions.items():
        p = inputs.published_pi[c]
        rows.append(
            [c, f"{r.kp:.5g}", f"{r.ki:.5g}", _fit_text(r.fit_rms_rel), f"{p.kp:.4g}",
             f"{p.ki:.6g}", _fit_text(summary.published_fit[c]),
             f"{summary.pi_margin[c]:.6f}"]
        )
    out.append(_table(["", "kp", "ki", "fit", "kp published", "ki published", "fit published",
                       f"b({g0},C published)"], rows))
    bad = [c for c, r in summary.reductions.items() if not (r.kp > 0 and r.ki > 0)]
    if bad:
        out.append(f"note: the reduced PI of {', '.join(bad)} has kp <= 0 or ki <= 0: its K has "
                   "no PI part with positive gains at this gamma")
    out += [f"note: {line}" for line in reduction_edge_messages(summary)]
    est = plants.by_index(summary.estimate_index)
    out += [
        "",
        f"Controller adaptation to G_est = {est.name} (farthest from {g0} unless "
        f"chosen): C_est = C {g0}/G_est, Hankel reduction to PI, ZOH at T = {inputs.sample_time_s:g} s",
        "",
    ]
    rows = []
    for c, a in summary.adapted.items():
        hsv = ", ".join(f"{v:.3g}" for v in a.hankel_singular_values)
        rows.append(
            [c, f"{a.kp:.6g}", f"{a.ki:.6g}", f"{100 * a.error_max_rel:.3f} %",
             f"{100 * a.error_rms_rel:.3f} %", hsv]
        )
    out.append(_table(["", "kp_est", "ki_est", "max err 0.1-1000 rad/s", "rms err", "Hankel s.v."], rows))
    pole = inputs.precompensator_pole_rad_s
    out += ["", f"Pre-compensators k (s + b)/(s + {pole:g}) for the published PIs on {g0}: the "
            "study's Cpre(jw0) T(jw0) = 1, and on the sampled loop Cpre T_d = 1 at "
            f"e^(jw0 T), T = {inputs.sample_time_s:g} s (the loop's default)", ""]
    rows = [
        [c, f"{f:g} Hz", f"{k:.6g}", f"{b:.6g}", *(f"{x:.6g}" for x in
                                                 summary.precompensators_sampled[c][f])]
        for c, by_f in summary.precompensators.items()
        for f, (k, b) in by_f.items()
    ]
    out.append(_table(["", "f", "k", "b (rad/s)", "k sampled", "b sampled (rad/s)"], rows))
    out += ["", *_robustness_tables(summary)]
    return "\n".join(out) + "\n"


def _stability_cell(loop) -> str:
    if loop.stable:
        return "yes"
    if not (loop.stable_continuous or loop.stable_sampled):
        return "NO (both)"
    return "NO (continuous)" if not loop.stable_continuous else "NO (sampled)"


def _robustness_rows(robustness: tuple) -> list[list[str]]:
    rows = []
    for r in robustness:
        for i, (c, loop) in enumerate(r.loops.items()):
            rows.append([r.name if i == 0 else "", c,
                         f"{r.nugap_to_nominal:.6f}" if i == 0 else "",
                         f"{loop.margin_nominal:.6f}", "holds" if loop.covered else "NO",
                         f"{loop.margin:.6f}", f"{loop.max_real_pole_rad_s:+.4f}",
                         f"{loop.max_pole_radius_sampled:.6f}", _stability_cell(loop)])
    return rows


def _fit_text(fit_rms_rel: float) -> str:
    """A PI's step-response fit as the table shows it: a percentage, or "unstable" for the
    cost of a PI that does not stabilise the nominal (no response to compare)."""
    from cosim.design.reduction import UNSTABLE_FIT

    return "unstable" if fit_rms_rel >= UNSTABLE_FIT else f"{100 * fit_rms_rel:.2f} %"


def _margin_text(margin: float, nominal: str) -> str:
    """b(G0, C) in a warning: 0 means the PI does not stabilise the nominal at all."""
    return f"{margin:.6f}" if margin > 0 else f"0 (the PI does not stabilise {nominal})"


def robustness_messages(summary: DesignSummary) -> tuple[list[str], list[str]]:
    """``(unstable, uncovered)``: one line per plant where a published PI is unstable, and one
    per plant outside the nu-gap guarantee of a PI (what ``cosim design`` prints on stderr)."""
    g0 = summary.plants.nominal.name
    unstable, uncovered = robustness_findings(summary)
    bad = []
    for r, characters in unstable:
        bad.append(f"unstable on {r.name}: " + ", ".join(
            f"PI {c} (continuous max Re {r.loops[c].max_real_pole_rad_s:+.4f} rad/s, sampled max "
            f"|z| {r.loops[c].max_pole_radius_sampled:.6f})" for c in characters))
    outside = [
        f"{r.name} is outside the nu-gap guarantee of {', '.join(characters)}: nu-gap to {g0} "
        f"{r.nugap_to_nominal:.6f} >= b({g0}, C) "
        f"{' / '.join(_margin_text(r.loops[c].margin_nominal, g0) for c in characters)} (robust "
        "stability is not guaranteed there; the closed-loop poles decide)"
        for r, characters in uncovered]
    return bad, outside


def _robustness_tables(summary: DesignSummary) -> list[str]:
    g0, t_s = summary.plants.nominal.name, summary.inputs.sample_time_s
    out = [f"Robust stability of the published PIs on each plant: guaranteed where nu-gap({g0}, G) "
           f"< b({g0}, C) (Vinnicombe); closed-loop poles continuous and sampled at T = {t_s:g} s "
           "(ZOH plant, discrete PI, direct coupling)", ""]
    out.append(_table(["plant", "PI", f"nu-gap to {g0}", f"b({g0},C)", "guarantee", "b(G,C)",
                       "max Re pole (rad/s)", "max |z| at T", "stable"],
                      _robustness_rows(summary.robustness)))
    bad, outside = robustness_messages(summary)
    out.append("")
    if not (bad or outside):
        out.append("Every plant is within the nu-gap guarantee of each PI, and every PI stabilises "
                   "every plant (continuous and sampled).")
    out += [f"warning: {line}" for line in outside]
    out += [f"error: {line}" for line in bad]
    out += ["", "The same for the reduced PIs (pi above: the bank a scenario's "
            "control.design_file of this design runs)", ""]
    out.append(_table(["plant", "PI", f"nu-gap to {g0}", f"b({g0},C)", "guarantee", "b(G,C)",
                       "max Re pole (rad/s)", "max |z| at T", "stable"],
                      _robustness_rows(summary.robustness_reduced)))
    reduced_bad = reduced_unstable_messages(summary)
    out.append("")
    out.append("warning: " + "; ".join(reduced_bad) if reduced_bad else
               "Every reduced PI stabilises every plant (continuous and sampled).")
    return out


def reduction_edge_messages(summary: DesignSummary) -> list[str]:
    """One line per reduced PI with a gain on an edge of the PI search's box (what ``cosim
    design`` warns of on stderr): the fit's optimum may lie beyond it."""
    lines = []
    for character, reduction in summary.reductions.items():
        for name, value, (low, high) in reduction.gains_on_bounds():
            edge = "lower" if value - low <= high - value else "upper"
            lines.append(f"the reduced PI {character} has {name} = {value:.6g} on the {edge} edge "
                         f"of its search range [{low:g}, {high:g}] ({_GAIN_UNITS[name]}): the best "
                         "fit to K may lie beyond it (the range suits stages of about the "
                         "shipped plants' gain)")
    return lines


_GAIN_UNITS = {"kp": "V/um", "ki": "V/(um s)"}


def reduced_unstable_messages(summary: DesignSummary) -> list[str]:
    """One line per plant where a reduced PI (``pi``) does not stabilise it: a scenario naming
    this design as its ``control.design_file`` is then refused when it loads."""
    unstable, _ = robustness_findings(summary, summary.robustness_reduced)
    return [f"the reduced PI(s) {', '.join(cs)} (pi) do not stabilise {r.name}: a scenario's "
            "control.design_file of this design is refused" for r, cs in unstable]
