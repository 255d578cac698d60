"""System level synthesis: SLS, eSLS (Alg. 4), iSLS (Alg. 5), time correlations, fast adaptation
and robust SLS with chance constraints (thesis Chapter 4, Appendix A.3, Section 8.2).

This module is the public face; the code lives in modules named for what they hold:

* :mod:`anticipatory.control.sls.core` — the stacked system (4.1), (4.4) and its conventions (read its
  docstring first), transfer matrices, the column-by-column solve of (A.19)-(A.23)
  (:func:`sls_feedback`), ``K = Φu Φx^{-1}``;
* :mod:`anticipatory.control.sls.precision` — :class:`Viapoint`, :class:`Correlation` (4.13),
  :func:`build_precision` and the block-sparse :class:`BlockPrecision`;
* :mod:`anticipatory.control.sls.esls` — :func:`esls` (Algorithm 4) with the adaptation maps of Section 4.3.2;
* :mod:`anticipatory.control.sls.structured` — the same solve without ``(N*nx)^2`` matrices (``method=
  "structured"``; the Panda at 50 Hz over 8 s, Section 4.4.2);
* :mod:`anticipatory.control.sls.iterative` — :func:`isls` (Algorithm 5), :class:`QuadraticCost`,
  :func:`psd_clip`;
* :mod:`anticipatory.control.sls.admm` — robust SLS with chance constraints by ADMM and the LQT-ADMM baseline
  (Section 8.2).
"""

from __future__ import annotations

from anticipatory.control.sls.admm import LQTADMMResult, RobustSLSResult, lqt_admm, project_chance_box, sls_admm
from anticipatory.control.sls.core import (
    SLSFeedback,
    block_lower_mask,
    delay_operator,
    feedback_from_responses,
    sls_feedback,
    solve_block_columns,
    stacked_transfer_matrices,
    trailing_cholesky,
    trailing_solve,
)
from anticipatory.control.sls.esls import ESLSResult, SLSMethod, esls
from anticipatory.control.sls.iterative import ISLSResult, QuadraticCost, _linearize, isls, psd_clip
from anticipatory.control.sls.precision import BlockPrecision, Correlation, Viapoint, build_precision, precision_matmul
from anticipatory.control.sls.structured import structured_esls

__all__ = [
    "stacked_transfer_matrices",
    "delay_operator",
    "trailing_cholesky",
    "solve_block_columns",
    "block_lower_mask",
    "sls_feedback",
    "SLSFeedback",
    "trailing_solve",
    "feedback_from_responses",
    "esls",
    "ESLSResult",
    "SLSMethod",
    "structured_esls",
    "Viapoint",
    "Correlation",
    "BlockPrecision",
    "build_precision",
    "precision_matmul",
    "QuadraticCost",
    "isls",
    "ISLSResult",
    "psd_clip",
    "project_chance_box",
    "sls_admm",
    "lqt_admm",
    "RobustSLSResult",
    "LQTADMMResult",
]

_ = _linearize  # kept importable from anticipatory.control.sls for existing callers (benchmarks)
