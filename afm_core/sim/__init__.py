"""The three-mode non-smooth tapping-mode cantilever model of the paper (Eq. (1)).

params: every parameter and the presets; dynamics: the compiled integrator with contact
events; steady: steady orbits by Newton on the period map; sweep: forward/backward
frequency sweeps with truth; truth: the mode-activity rule; plot: the paper's Fig. 2.
"""
