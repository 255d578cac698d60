"""Pouring experiments of thesis Section 7.4.2: scripted demonstrator, tasks, demonstration databases.

Modules: :mod:`~anticipatory.experiments.pouring.demonstrator` (the closed-loop scripted teacher),
:mod:`~anticipatory.experiments.pouring.task` (``PouringTask`` for 1D/2D/3D contexts, ``SyntheticTiltTask``),
:mod:`~anticipatory.experiments.pouring.make_database` (``python -m
anticipatory.experiments.pouring.make_database``). The scene
itself is :mod:`anticipatory.experiments.pouring.scene`; the study is :mod:`anticipatory.experiments.pouring.active`.

Database files (``data/pouring_1d.npz``: 100 contexts, ``data/pouring_2d.npz``: 20 x 20 grid,
``data/pouring_test.npz``: 6 contexts of a 30-sphere scene, committed for the tests), written with
``numpy.savez_compressed``, readable with ``allow_pickle=False``:

===================  ============  =============================================================
key                  shape, dtype  meaning
===================  ============  =============================================================
``contexts``         (M, D_s) f8   context of each demonstration, in [0.05, 1]
``context_names``    (D_s,) str    ``pitcher_fill`` [, ``mug_fill``]
``trajectories``     (M, T, 1) f8  pitcher tilt about its lip (rad) at T evenly spaced times over
                                   the episode's trajectory phase (``meta.scene.duration`` s)
``n_spheres``        (M,) i8       spheres in the pitcher = round(pitcher fill x n_full)
``target``           (M,) i8       desired spheres in the mug (1D: mug_full; 2D: round(mug fill x
                                   mug_full))
``in_mug``           (M,) i8       spheres in the mug at the end of the demonstration
``in_pitcher``       (M,) i8       spheres left in the pitcher
``spilled``          (M,) i8       spheres elsewhere (in_mug + in_pitcher + spilled = n_spheres)
``meta``             () str        JSON: ``scene`` (all :class:`~anticipatory.experiments.pouring.scene.
                                   PouringConfig` fields), ``demonstrator`` (DemonstratorParams),
                                   ``seed``, ``dims``, ``n_samples`` (= T), ``version`` (1)
===================  ============  =============================================================
"""

__all__: list[str] = []
