"""attclf: stability attention in control Lyapunov functions for end-to-end driving.

Wang, Xiao et al., "Learning Stability Attention in Vision-based End-to-end Driving
Policies", L4DC 2023. Modules follow the paper's data flow; see docs/ARCHITECTURE.md.
"""

__version__ = "0.1.0"
