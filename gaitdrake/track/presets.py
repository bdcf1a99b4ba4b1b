"""Named tracking presets and multi-start tracking (the configurations `gaitdrake track` uses).

Tracking an unstable walker through contact ends in a local minimum: on one gait cycle of six
synthetic trials, small changes of the settings move the fit by ±0.3 cm (README, tracking). A
preset therefore lists one or more *starts*, whole tracking runs with different settings, and
`track_best` keeps the one whose scaled markers fit the trial best. Each start is deterministic,
so the best of them is too.
"""
from __future__ import annotations

import dataclasses

from gaitdrake.errors import ConfigError
from gaitdrake.io.records import Trial
from gaitdrake.track.shooting import TrackConfig, TrackResult, track_trial

PRESETS = ("own-body", "generic")


def preset_starts(name: str) -> tuple[TrackConfig, ...]:
    """The starts (TrackConfigs) of a named preset.

    "generic": one start, the TrackConfig defaults, the seed's scaling inside the loss; for a
        skeleton that is not the subject's (the amortisation gap and the warm start track on the
        VAE's one), where the scaling must absorb the body.
    "own-body": for a trial tracked on a skeleton scaled to its own subject (gaitdrake track
        when the trial records height and mass): raw-loss windows and refinement (80
        iterations), a polish with the scaling in the loss (30), w_torque 0.01; a second start
        adds the refinement's saturation term (w_saturation 1). Measured on one cycle of six
        synthetic trials (benchmarks/track.py, methods gauss-newton-ownbody with and without
        --set w_saturation=1.0): the first start 0.81 / 0.66 / 0.88 and 1.10 / 0.78 / 0.95 cm,
        the second 0.82 / 0.73 / 0.83 and 0.96 / 0.82 / 1.25 cm, the better of the two
        0.81 / 0.66 / 0.83 and 0.96 / 0.78 / 0.95 cm, every one ≤ 1 cm (the generic preset:
        0.69 / 0.50 / 1.00 and 2.29 / 0.80 / 1.70 cm). About 120 s per start and cycle on the
        idle machine.
    """
    if name == "generic":
        return (TrackConfig(),)
    if name == "own-body":
        first = TrackConfig(scaling_in_loss=False, refine_iterations=80, polish_iterations=30,
                            w_torque=0.01)
        return first, dataclasses.replace(first, w_saturation=1.0)
    raise ConfigError(f"track preset {name!r}: expected one of {PRESETS}")


def track_best(trial: Trial, configs, *, physics=None, cycles: int | None = None,
               progress: bool = False) -> TrackResult:
    """Track `trial` once per config (gaitdrake.track.shooting.track_trial) and return the result of least
    marker RMSE. Its rollout.meta gains "start" (the index of the config kept) and
    "starts_rmse_cm" (every start's RMSE); its seconds are the total over the starts.

    configs: a non-empty sequence of TrackConfig; physics, cycles, progress: as track_trial
    (one Physics is built for all starts when None).
    """
    configs = tuple(configs)
    if not configs:
        raise ConfigError("track_best: no configs given")
    own = physics is None and len(configs) > 1
    if own:
        from gaitdrake.physics.bridge import Physics
        from gaitdrake.body.skeleton import subject_of

        physics = Physics(subject_of(trial), workers=0)
    try:
        results = [track_trial(trial, physics=physics, config=c, cycles=cycles,
                               progress=progress) for c in configs]
    finally:
        if own:
            physics.close()
    best = min(range(len(results)), key=lambda i: results[i].marker_rmse_m)
    out = dataclasses.replace(results[best], seconds=sum(r.seconds for r in results))
    out.rollout.meta.update({"start": best,
                             "starts_rmse_cm": [100.0 * r.marker_rmse_m for r in results]})
    return out
