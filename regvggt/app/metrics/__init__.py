"""Evaluation metrics of streaming 3D reconstruction, as the papers report them, one module per kind.

* ``trajectory`` -- TUM files, association, Umeyama Sim(3) alignment, ATE and RPE
* ``depth``      -- video depth Abs Rel and δ<1.25 with per-sequence scale (and shift)
* ``points``     -- point-cloud Accuracy, Completion and Normal Consistency
"""
