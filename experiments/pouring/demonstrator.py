"""Scripted demonstrator for the pouring scene: the stand-in for the thesis's human teacher.

Section 7.4.2 (2D context): "we manually implement a controller performing the task, which is used
as the human demonstrator (note that the demonstrations may not be perfect, e.g., when there is not
enough liquid in the pitcher initially to fill the mug to its desired level)". This module is that
controller. It observes the scene in closed loop at the control rate and commands the tilt angle:

1. tilt fast to an approach angle below the pour onset (the spheres behave like a granular medium,
   they start to flow when the lip wall nears horizontal, earlier for a fuller pitcher);
2. tilt slowly while pouring, watching how many spheres have left the pitcher;
3. once ``target - anticipation - return_time * flow`` spheres have left (the spheres that will
   still leave while the pitcher turns back, from the flow rate over the last 0.1 s), tilt back;
4. if the pitcher empties before the target is reached, hold the tilt (the thesis: "we do not bring
   the pitcher back to its horizontal position when it is fully emptied").

Human-like variation comes from a per-demonstration random draw (seeded): the two tilt speeds
(+-15 %), a reaction delay (0-100 ms) before turning back and the anticipation (+-1 sphere).
The recorded tilt is resampled to ``n_samples`` points over the episode (the ProMP input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anticipatory.experiments.pouring.scene import PouringOutcome, PouringScene, ee_pose_from_tilt

__all__ = ["DemonstratorParams", "Demonstration", "TiltDemonstrator"]


@dataclass(frozen=True)
class DemonstratorParams:
    """Nominal behaviour of the scripted teacher (before the per-demo random variation)."""

    fast_rate: float = 2.5  # rad/s up to the approach angle and when turning back
    approach: float = 1.2  # rad, below the pour onset of a full pitcher (about 1.5 rad)
    slow_rate: float = 0.35  # rad/s while pouring
    max_tilt: float = 2.3  # rad
    anticipation: int = 2  # spheres
    return_time: float = 0.25  # s of flow anticipated when deciding to turn back
    rate_window: float = 0.1  # s over which the flow rate is estimated
    variation: float = 0.15  # relative spread of the two rates
    max_delay: float = 0.1  # s


@dataclass(frozen=True)
class Demonstration:
    """One demonstration: the tilt trajectory (T,), the hand trajectory (T, 6) and the outcome."""

    tilt: np.ndarray
    ee: np.ndarray
    outcome: PouringOutcome
    target: int


class TiltDemonstrator:
    """Closed-loop pouring controller that plays the human teacher (see the module docstring)."""

    def __init__(self, scene: PouringScene, params: DemonstratorParams | None = None, n_samples: int = 60):
        if n_samples < 2:
            raise ValueError(f"n_samples must be >= 2, got {n_samples}")
        self.scene = scene
        self.params = params if params is not None else DemonstratorParams()
        self.n_samples = int(n_samples)

    def demonstrate(self, n_spheres: int, target: int, *, grasp: float = 0.5, seed: int = 0) -> Demonstration:
        """Pour ``target`` spheres from a pitcher holding ``n_spheres``; ``seed`` fixes the variation."""
        if target < 0:
            raise ValueError(f"target must be >= 0, got {target}")
        prm = self.params
        rng = np.random.default_rng(seed)
        fast = prm.fast_rate * (1 + prm.variation * rng.uniform(-1, 1))
        slow = prm.slow_rate * (1 + prm.variation * rng.uniform(-1, 1))
        delay = prm.max_delay * rng.uniform()
        anticipation = prm.anticipation + int(rng.integers(-1, 2))
        cfg = self.scene.config
        step = 1.0 / cfg.control_hz
        approach = prm.approach * (1 + 0.5 * prm.variation * rng.uniform(-1, 1))
        st = {"theta": 0.0, "phase": "onset", "t_reached": None}
        history: list[int] = []
        lag = max(1, int(round(prm.rate_window * cfg.control_hz)))

        def controller(t_s: float, scene: PouringScene) -> float:
            _, in_pitcher, _ = scene.count()
            poured = n_spheres - in_pitcher
            history.append(poured)
            # Flow rate over the last rate_window seconds (spheres/s): the teacher anticipates the
            # spheres that will still leave while the pitcher turns back.
            flow = (history[-1] - history[max(0, len(history) - 1 - lag)]) / prm.rate_window
            expected = anticipation + prm.return_time * flow
            if st["phase"] in ("onset", "pour"):
                if in_pitcher == 0 and 0 < poured < target:
                    st["phase"] = "hold"  # empty before the target: keep it tilted
                elif poured >= max(target - expected, 1) or target == 0:
                    if st["t_reached"] is None:
                        st["t_reached"] = t_s
                    if t_s - st["t_reached"] >= delay:
                        st["phase"] = "back"
                elif poured > 0 or st["theta"] >= approach:
                    st["phase"] = "pour"
            if st["phase"] == "onset":
                st["theta"] = min(st["theta"] + fast * step, approach)
            elif st["phase"] == "pour":
                st["theta"] = min(st["theta"] + slow * step, prm.max_tilt)
            elif st["phase"] == "back":
                st["theta"] = max(st["theta"] - fast * step, 0.0)
            return st["theta"]

        outcome, thetas = self.scene.rollout_controller(controller, n_spheres, grasp=grasp, seed=seed)
        # The tilt is held between control steps; resample it on n_samples evenly spaced times.
        t_ctrl = np.arange(thetas.shape[0]) * step
        t_out = np.linspace(0.0, cfg.duration, self.n_samples)
        tilt = np.interp(t_out, t_ctrl, thetas)
        return Demonstration(tilt=tilt, ee=ee_pose_from_tilt(tilt, grasp, cfg), outcome=outcome, target=int(target))
