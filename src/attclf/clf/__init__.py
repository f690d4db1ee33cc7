"""Control Lyapunov functions with stability attention, the lane-keeping CLF-QP and its layer.

* :mod:`attclf.clf.lyapunov`: the att-CLFs (:func:`lane_keeping_clf`, :class:`StateFeedbackCLF`).
* :mod:`attclf.clf.builder`: the one builder of the relaxed CLF-QP's matrices (:func:`clf_qp_problem`).
* :mod:`attclf.clf.layer`: :class:`AttCLFQP`, the QP layer of every CLF policy and controller.
"""

from attclf.clf.builder import clf_qp_problem
from attclf.clf.layer import AttCLFQP, AttCLFQPConfig, CLFQPConfig
from attclf.clf.lyapunov import (
           CLFTerms,
           StateFeedbackCLF,
           clf_constraint,
           lane_keeping_clf,
           lane_keeping_terms,
)

__all__ = ["AttCLFQP", "AttCLFQPConfig", "CLFQPConfig", "CLFTerms", "StateFeedbackCLF", "clf_constraint",
           "clf_qp_problem", "lane_keeping_clf", "lane_keeping_terms"]
