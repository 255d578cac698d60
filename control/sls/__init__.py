"""System level synthesis: SLS, eSLS (Alg. 4), iSLS (Alg. 5), time correlations, fast adaptation
and robust SLS with chance constraints (thesis Chapter 4, Appendix A.3, Section 8.2).

This module is the public face; the code lives in modules named for what they hold:

* :mod:`anticipatory.control.sls.common` — the helpers the modules share (stacked dynamics and
  shape checks, batched mat-vec);
* :mod:`anticipatory.control.sls.core` — the stacked system (4.1), (4.4) and its conventions (read its
  docstring first), transfer matrices, the column-by-column solve of (A.19)-(A.23)
  (:func:`sls_feedback`), ``K = Φu Φx^{-1}``;
* :mod:`anticipatory.control.sls.precision` — :class:`Viapoint`, :class:`Correlation` (4.13),
  :func:`build_precision` and the block-sparse :class:`BlockPrecision`;
* :mod:`anticipatory.control.sls.esls` — :func:`esls` (Algorithm 4) with the adaptation maps of Section 4.3.2;
* :mod:`anticipatory.control.sls.structured` — the same solve without ``(N*nx)^2`` matrices (``method=
  "structured"``; the Panda at 50 Hz over 8 s, Section 4.4.2);
* :mod:`anticipatory.control.sls.iterative` — :func:`isls` (Algorithm 5), :class:`QuadraticCost`,
  :func:`psd_clip`, :func:`linearize`;
* :mod:`anticipatory.control.sls.admm` — robust SLS with chance constraints by ADMM and the LQT-ADMM baseline
  (Section 8.2).
"""

from __future__ import annotations

import importlib

# Public names and the submodule that defines each (the one table).
_EXPORTS: dict[str, str] = {
    "stacked_transfer_matrices": ".core",
    "delay_operator": ".core",
    "trailing_cholesky": ".core",
    "solve_block_columns": ".core",
    "block_lower_mask": ".core",
    "sls_feedback": ".core",
    "SLSFeedback": ".core",
    "trailing_solve": ".core",
    "feedback_from_responses": ".core",
    "esls": ".esls",
    "ESLSResult": ".esls",
    "SLSMethod": ".esls",
    "structured_esls": ".structured",
    "Viapoint": ".precision",
    "Correlation": ".precision",
    "BlockPrecision": ".precision",
    "build_precision": ".precision",
    "precision_matmul": ".precision",
    "QuadraticCost": ".iterative",
    "isls": ".iterative",
    "ISLSResult": ".iterative",
    "psd_clip": ".iterative",
    "linearize": ".iterative",
    "project_chance_box": ".admm",
    "sls_admm": ".admm",
    "lqt_admm": ".admm",
    "RobustSLSResult": ".admm",
    "LQTADMMResult": ".admm",
}

__all__ = list(_EXPORTS)

# Imported eagerly, not lazily: the function ``esls`` must win over the submodule ``esls`` (importing a
# submodule binds its name on the package, which would hide a lazy ``__getattr__``).
for _name, _module in _EXPORTS.items():
    globals()[_name] = getattr(importlib.import_module(_module, __name__), _name)
del _name, _module
