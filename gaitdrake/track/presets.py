"""Named tracking presets and multi-start tracking (the configurations `gaitdrake track` uses).

Tracking an unstable walker through contact ends in a local minimum, which small changes of the
settings move by a few millimetres. A preset therefore lists one or more *starts*, whole tracking
runs with different settings, and `track_best` keeps the one whose scaled markers fit the trial
best. Each start is deterministic, so the best of them is too.
"""
from __future__ import annotations

import dataclasses

from gaitdrake.body.skeleton import subject_of
from gaitdrake.errors import ConfigError
from gaitdrake.io.records import Trial
from gaitdrake.physics.bridge import Physics
from gaitdrake.track.shooting import TrackConfig, TrackResult, prepare_trial, track_prepared

PRESETS = ("own-body", "generic")


def preset_starts(name: str) -> tuple[TrackConfig, ...]:
    """The starts (TrackConfigs) of a named preset.

    "generic": one start, the TrackConfig defaults, the seed's scaling inside the loss; for a
        skeleton that is not the subject's (the amortisation gap and the warm start track on the
        VAE's one), where the scaling must absorb the body.
    "own-body": for a trial tracked on a skeleton scaled to its own subject (gaitdrake track
        when the trial records height and mass): raw-loss windows and refinement (80
        iterations), a polish with the scaling in the loss (30), w_torque 0.01. Fitting the raw
        markers first keeps the pelvis physically held (with the scaling in the loss from the
        start, the optimiser can let it fall sideways and hide that in the scaling). A second
        start adds the refinement's saturation term (w_saturation 1), which frees torques
        frozen at their limits; neither start is better on every trial.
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
    """Track `trial` once per config (gaitdrake.track.shooting.track_prepared, on one prepare_trial:
    the resampling and IK are shared) and return the result of least
    marker RMSE. Its rollout.meta gains "start" (the index of the config kept) and
    "starts_rmse_cm" (every start's RMSE); its seconds are the total over the starts.

    configs: a non-empty sequence of TrackConfig; physics, cycles, progress: as track_trial
    (one Physics is built for all starts when None).
    """
    configs = tuple(configs)
    if not configs:
        raise ConfigError("track_best: no configs given")
    own = physics is None
    if own:
        physics = Physics(subject_of(trial), workers=0)
    try:
        prep = prepare_trial(trial, physics)  # resampling and IK: the same for every start
        results = [track_prepared(prep, physics=physics, config=c, cycles=cycles,
                                  progress=progress) for c in configs]
    finally:
        if own:
            physics.close()
    best = min(range(len(results)), key=lambda i: results[i].marker_rmse_m)
    out = dataclasses.replace(results[best], seconds=sum(r.seconds for r in results))
    out.rollout.meta.update({"start": best,
                             "starts_rmse_cm": [100.0 * r.marker_rmse_m for r in results]})
    return out
