"""Table 1 (top): the sampled runtime-contract check, with the ablations the paper lacks.

Every condition runs the same adversarial samples (`experiments/adversarial.py`, seed 2026 by default)
through `shield_step` with parts of the pipeline switched off, and counts violations of Theorem 1 by the
independent auditor (`paco_jax.audit.audit_sample`, default tolerances of the dtype; `audited_samples`):

  No Proj.                 boxes and margin off (gate and tank on), as the paper's "No Proj." row
  PaCo + Proj.             the full shield
  PaCo w/o margin stage    boxes on, margin stage off
  PaCo w/o tank            tank off (beta = 1; E booked unclamped)
  PaCo w/o gate            every delivered proposal accepted
  PaCo + Proj., at scale   the full shield on `scale_n` independent samples (10^6 by default)
  PaCo + Proj., sequences  `sequences` x `steps` samples, the tank and all shield state carried by lax.scan
                           (adversarial proposals, valid measurements: one stop would end a sequence)

"Margin viol." is the paper's column: the share of samples whose applied schedule is non-finite or violates
Eq. 3 (the auditor's margin check, which a NaN fails). "Used" is the share in which the proposal's own
schedule reached the projection (accepted by the gate, no governor intervention); "Viol. given used" is the
margin-violation rate among those. Then the auditor's other checks as rates over N: Box, Tank bounds, beta,
Alg. 3 (conditions that run Alg. 3's tank), Eq. 7 and Contract (any conclusion of Theorem 1). These samples
draw the port's state at random (no dynamics), so they have no port interval: the residual and the storage
inequality are audited in the dynamic part. Terminated samples (safety stops) are outside Theorem 1's
scope and count as kept.

Dynamic part (`table1_top_dynamic`, `dynamic_table`): the same conditions, plus the tank removed entirely
(`enable_tank=False, enable_tank_accounting=False`: beta = 1, E constant) and two non-passive ports under
the full shield, on sequences in which the admittance port integrates Eq. 1 against a contact
(`experiments/dynamic_contract.py`: wall, stick-slip friction, release, adversarial proposal streams and
measurement events), `sequences` x `steps` samples per condition and `scale_n` for the full shield at
scale. Every applied sample is audited by `paco_jax.audit` (independent of the shield); the columns are its
per-check counts: Viol. (box or margin, the paper's), Box, Margin (Eq. 3), Tank bounds, beta, Alg. 3
(the booking, for conditions that run Alg. 3's tank), Eq. 7, Residual (the port's Eq. 6 over its own
interval), Storage (S_k - S_{k-1} <= F^T v dt) and Contract (any of them).

Which ablation can break which conclusion (for finite proposals; the non-finite ones reach the schedule only
with the gate off):

* Eq. 7 holds whenever E is booked as in Alg. 3, whether or not beta scales ("PaCo w/o tank" included):
  with theta_k = theta_{k-1} + beta (theta_pass - theta_{k-1}) and beta in [0, 1], the positive parts scale,
  so V_k(theta_k) - V_k(theta_{k-1}) <= A_k(theta_k, theta_{k-1}) = beta A_k(theta_pass, theta_{k-1})
  (|x_k| <= x_bar, |v_k| <= v_bar); and E_k - E_{k-1} = min(E_max, E_{k-1} + P_D) - E_{k-1} - alpha beta A
  <= P_D - alpha beta A; summed, the left side of Eq. 7 is <= P_D - (alpha - 1) beta A <= P_D. Only the clamp
  E_k >= E_min of the scaling tank could add energy, and it acts only on rounding (alpha beta A <= E^- -
  E_min exactly), except where a negative damping credit (a damping below zero, i.e. the box off) has
  drained E^- below E_min, which the "No Proj." row shows. Without any booking (E constant) a positive
  switch is unpaid: Eq. 7 breaks.
* The tank bounds hold whenever beta scales; booking without scaling overdraws E (below E_min; above E_max
  is impossible, E^- is clamped there); without booking E never moves.
* beta is in [0, 1] by construction in every condition (min(1, a ratio >= 0), or 1).
* The residual is the port's: no shield stage enters it, except through the schedule the port holds.
  Backward Euler with M, K >= 0 has eps = -1/2 M dv^2 - 1/2 K dx^2 <= 0, and a governor scale s in [0, 1]
  keeps it <= 0 (eps is convex in s, <= 0 at s = 0 and s = 1); so only a negative mass or stiffness (the box
  off) or a non-passive port can break it.
* Boxes and margin hold whenever their stages run (the interpolation is convex and the margin affine).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments.adversarial import sample_batch, sample_input, sample_state
from experiments.dynamic_contract import dynamic_counts
from experiments.tables import provenance
from paco_jax.audit import AuditSample, audit_sample, default_tolerances
from paco_jax.config import CandidateKind, ShieldConfig
from paco_jax.reporting import Table, rate_with_interval, write_table
from paco_jax.shield import shield_step

CONDITIONS = (
    ("No Proj.", dict(enable_box=False, enable_margin=False)),
    ("PaCo + Proj.", {}),
    ("PaCo w/o margin stage", dict(enable_margin=False)),
    ("PaCo w/o tank", dict(enable_tank=False)),
    ("PaCo w/o gate", dict(enable_gate=False)),
)
DYNAMIC_CONDITIONS = CONDITIONS[:4] + (
    ("PaCo w/o tank accounting (E constant)", dict(enable_tank=False, enable_tank_accounting=False)),
) + CONDITIONS[4:]
NON_PASSIVE_PORTS = (("PaCo + Proj., forward-Euler port", "forward_euler"),
                     ("PaCo + Proj., port one sample late", "late_schedule"))
COUNT_FIELDS = ("n", "used", "margin", "margin_used", "box", "tank_bounds", "beta", "alg3", "eq7", "nonfinite",
                "viol", "contract")
CHUNK = 1 << 17


@dataclasses.dataclass(frozen=True)
class ContractSettings:
    n: int = 1000
    scale_n: int = 1_000_000
    sequences: int = 256
    steps: int = 1000
    seed: int = 2026
    dtype: str = "float32"

    def __post_init__(self):
        for name, low, high in (("n", 1, 10**10), ("scale_n", 0, 10**11), ("sequences", 0, 10**7),
                                ("steps", 1, 10**7), ("seed", 0, 2**32 - 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"contract setting {name} must be an integer in [{low}, {high}], got {value!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"contract setting dtype must be 'float32' or 'float64', got {self.dtype!r}")


def audited_samples(config: ShieldConfig, prev, inputs, trace) -> AuditSample:
    """The auditor's samples of shield steps on adversarial inputs: theta_{k-1}, E_{k-1} from the state before,
    theta_k, E_k, beta from the trace, the port's state x_k, v_k as the input gave it (not as the shield used
    it), no port interval (the states are drawn, not integrated)."""
    return AuditSample(
        theta_prev=prev.theta, theta=trace.theta, tank_prev=prev.tank_energy, tank=trace.tank_energy,
        beta=trace.beta, dt_s=inputs.dt_s, position_prev=inputs.position, velocity_prev=inputs.velocity,
        position=inputs.position, velocity=inputs.velocity, force=inputs.wrench,
        has_interval=jnp.zeros_like(trace.terminated), applied=~trace.terminated & trace.dt_ok,
        shield_tank=jnp.full_like(trace.terminated, config.enable_tank))


def _counts(config, prev, inputs, new, trace, mask):
    del new
    check = audit_sample(config, audited_samples(config, prev, inputs, trace),
                         default_tolerances(trace.theta.mass.dtype))
    used = (trace.candidate == CandidateKind.FRESH) & mask
    total = lambda flags: jnp.sum((flags & mask).astype(jnp.int32))  # noqa: E731 (a chunk is < 2^31)
    return {"n": total(jnp.ones_like(mask)), "used": total(used), "margin": total(check.margin),
            "margin_used": total(check.margin & used), "box": total(check.box),
            "tank_bounds": total(check.tank_bounds), "beta": total(check.beta), "alg3": total(check.alg3),
            "eq7": total(check.eq7), "nonfinite": total(check.nonfinite), "viol": total(check.viol),
            "contract": total(check.contract)}


def _independent_counter(config: ShieldConfig, chunk: int, dtype):
    @jax.jit
    def count(key, valid):
        prev, inputs = sample_batch(config, key, chunk, dtype=dtype)
        new, trace = jax.vmap(lambda s, i: shield_step(config, s, i))(prev, inputs)
        return _counts(config, prev, inputs, new, trace, jnp.arange(chunk) < valid)
    return count


def _accumulate(count, key, total: int, block: int) -> dict[str, int]:
    """Sum `count(fold_in(key, i), valid)` over blocks of `block` items until `total` items are counted."""
    totals = dict.fromkeys(COUNT_FIELDS, 0)
    for index in range(math.ceil(total / block)):
        result = count(jax.random.fold_in(key, index), min(block, total - index * block))
        for field, value in result.items():
            totals[field] += int(value)
    return totals


def run_independent(config: ShieldConfig, key, n: int, dtype) -> dict[str, int]:
    """Violation counts over `n` independent adversarial samples, in chunks of at most 2^17."""
    chunk = min(n, CHUNK)
    return _accumulate(_independent_counter(config, chunk, dtype), key, n, chunk)


def scan_sequence(config: ShieldConfig, key, steps: int, dtype):
    """One adversarial run of `steps` samples with all shield state carried by `lax.scan`.

    Proposals are adversarial, measurements valid (`measurement_faults=False`) so that one stop does not
    end the run. Returns (previous state, input, new state, trace), each with a leading `steps` axis.
    """
    k_state, k_steps = jax.random.split(key)
    state0 = sample_state(config, k_state, 0.0, dtype)

    def body(carry, step_key):
        state, time_s = carry
        inputs = sample_input(config, step_key, state, time_s, measurement_faults=False)
        new, trace = shield_step(config, state, inputs)
        dt = jnp.where(trace.dt_ok, inputs.dt_s, config.dt_s)
        return (new, time_s + dt), (state, inputs, new, trace)

    return jax.lax.scan(body, (state0, jnp.zeros((), state0.tank_energy.dtype)), jax.random.split(k_steps, steps))[1]


def run_sequences(config: ShieldConfig, key, sequences: int, steps: int, dtype) -> dict[str, int]:
    """Violation counts over `sequences` scanned runs of `steps` samples each, state carried."""
    block = max(1, min(sequences, CHUNK // steps))

    @jax.jit
    def count(block_key, valid):
        records = jax.vmap(lambda k: scan_sequence(config, k, steps, dtype))(jax.random.split(block_key, block))
        mask = jnp.broadcast_to((jnp.arange(block) < valid)[:, None], (block, steps)).reshape(-1)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), records)
        return _counts(config, *flat, mask)

    return _accumulate(count, key, sequences, block)


def _row(label: str, counts: dict[str, int]) -> list[str]:
    n = counts["n"]
    used = counts["used"]
    return [label, str(n), f"{used / n:.3f}", rate_with_interval(counts["margin"], n),
            rate_with_interval(counts["margin_used"], used) if used else "--"] + [
        f"{counts[name] / n:.4f}" for name in ("box", "tank_bounds", "beta", "alg3", "eq7")] + [
        rate_with_interval(counts["contract"], n)]


COLUMNS = ["Condition", "N", "Used", "Margin viol. [95% CI]", "Viol. given used [95% CI]", "Box", "Tank bounds",
           "beta", "Alg. 3", "Eq. 7", "Contract [95% CI]"]


DYNAMIC_COLUMNS = ["Condition", "Port", "N audited", "Viol. [95% CI]", "Box", "Margin", "Tank bounds", "beta",
                   "Alg. 3", "Eq. 7", "Residual", "Storage", "Contract [95% CI]"]


def _dynamic_row(label: str, port: str, counts) -> list[str]:
    n = counts.audited
    return [label, port.replace("_", " "), str(n), rate_with_interval(counts.viol, n)] + [
        str(getattr(counts, name)) for name in ("box", "margin", "tank_bounds", "beta", "alg3", "eq7", "residual",
                                                "storage")] + [rate_with_interval(counts.contract, n)]


def dynamic_table(settings: ContractSettings, progress=print):
    """Table 1 (top), dynamic part: the auditor's counts per check and condition (see the module docstring).

    Returns (table, {label: AuditCounts}). Byte for byte the same for the same settings and code.
    """
    if settings.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("contract setting dtype float64 needs jax_enable_x64 (paco run ... --dtype float64 sets it)")
    dtype = jnp.dtype(settings.dtype)
    key = jax.random.fold_in(jax.random.key(settings.seed), 3)
    base = ShieldConfig()
    runs = [(label, base.replace(**switches), "backward_euler") for label, switches in DYNAMIC_CONDITIONS]
    runs += [(label, base, port) for label, port in NON_PASSIVE_PORTS]
    results, rows = {}, []
    for label, config, port in runs:
        if not settings.sequences:
            break
        counts, _ = dynamic_counts(config, key, settings.sequences, settings.steps, dtype, port)
        results[label] = counts
        rows.append(_dynamic_row(label, port, counts))
        progress(f"  dynamic {label}: {counts.contract}/{counts.audited} samples break the contract")
    scale_sequences = settings.scale_n // settings.steps
    if scale_sequences:
        label = f"PaCo + Proj., at scale ({scale_sequences} x {settings.steps})"
        counts, _ = dynamic_counts(base, jax.random.fold_in(key, 1), scale_sequences, settings.steps, dtype)
        results[label] = counts
        rows.append(_dynamic_row(label, "backward_euler", counts))
        progress(f"  dynamic {label}: {counts.contract}/{counts.audited} samples break the contract")
    table = Table(
        name="table1_top_dynamic",
        title="Table 1 (top), dynamic: Theorem 1 audited on the admittance port against contact",
        columns=DYNAMIC_COLUMNS, rows=rows,
        provenance=provenance(settings.seed, command=False, wall_clock=False, dtype=settings.dtype,
                              sequences=settings.sequences, steps=settings.steps, scale_n=settings.scale_n),
        notes=["Per condition: sequences x steps samples of experiments/dynamic_contract.py; N audited: the applied "
               "(non-terminated) ones. Counts per check of paco_jax.audit; Viol.: box or margin; intervals: "
               "Wilson 95%.",
               "Which ablation can break which check, and why the others cannot: experiments/contract.py docstring."])
    return table, results


def contract_table(settings: ContractSettings, progress=print) -> tuple[Table, dict[str, dict[str, int]]]:
    """Run every condition and build the table (counts are returned too, for tests and benchmarks)."""
    if settings.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("contract setting dtype float64 needs jax_enable_x64 (paco run ... --dtype float64 sets it)")
    dtype = jnp.dtype(settings.dtype)
    key = jax.random.key(settings.seed)
    base = ShieldConfig()
    results, rows = {}, []
    started = time.perf_counter()
    for label, switches in CONDITIONS:
        counts = run_independent(base.replace(**switches), key, settings.n, dtype)
        results[label] = counts
        rows.append(_row(label, counts))
        progress(f"  {label}: {counts['margin']}/{counts['n']} margin violations")
    if settings.scale_n:
        label = "PaCo + Proj., at scale"
        counts = run_independent(base, jax.random.fold_in(key, 1), settings.scale_n, dtype)
        results[label] = counts
        rows.append(_row(label, counts))
        progress(f"  {label}: {counts['margin']}/{counts['n']} margin violations")
    if settings.sequences:
        label = f"PaCo + Proj., {settings.steps}-step sequences"
        counts = run_sequences(base, jax.random.fold_in(key, 2), settings.sequences, settings.steps, dtype)
        results[label] = counts
        rows.append(_row(label, counts))
        progress(f"  {label}: {counts['margin']}/{counts['n']} margin violations")
    progress(f"  {time.perf_counter() - started:.1f} s")
    table = Table(
        name="table1_top", title="Table 1 (top): sampled runtime contract under adversarial proposals",
        columns=COLUMNS, rows=rows,
        provenance=provenance(settings.seed, command=False, wall_clock=False, dtype=settings.dtype),
        notes=["Paper (Table 1 top, N=1000 each): No Proj. 0.505, PaCo + Proj. 0.000 margin violations.",
               "Adversarial distribution: experiments/adversarial.py docstring. Intervals: Wilson 95%.",
               "Used: the proposal's own schedule reached the projection (gate accepted, governor safe/soft/impact).",
               "Checks: paco_jax.audit (rates over N); no port interval in these samples, so the residual and the "
               "storage inequality are in the dynamic table."])
    return table, results


def run(settings: ContractSettings, out_dir: Path) -> Table:
    print(f"Table 1 (top): sampled contract, N={settings.n} per condition, seed {settings.seed}, {settings.dtype}")
    table, _ = contract_table(settings)
    paths = write_table(table, out_dir)
    print()
    print(table.markdown())
    print("wrote " + ", ".join(str(p) for p in paths))
    print(f"Table 1 (top), dynamic: {settings.sequences} x {settings.steps} samples per condition")
    started = time.perf_counter()
    dynamic, _ = dynamic_table(settings)
    print(f"  {time.perf_counter() - started:.1f} s")
    paths = write_table(dynamic, out_dir)
    print()
    print(dynamic.markdown())
    print("wrote " + ", ".join(str(p) for p in paths))
    return table
