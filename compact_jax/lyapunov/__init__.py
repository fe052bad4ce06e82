"""Neural Lyapunov function on TD-MPC's latent space and the stability metrics the coefficient search uses
(COM-PACT, Sec. "Performance Evaluation Function").

- ``model``: ``LyapunovNet``, V(z) positive definite with V(z*) = 0 exactly;
- ``metrics``: violations, sum_increase, monotone, settle_step, final_v, stable from a V trace (``StabilityCriteria``);
- ``closed_loop``: the evaluation contract — V traces of closed-loop episodes of (populations of) controllers,
  scored through the dense reference encoder;
- ``train`` / ``data``: the losses and update loop; the pendulum's closed-loop training data and labels;
- ``io``: V checkpoints shipped inside the agent checkpoint (``<agent>/lyapunov``);
- ``certificate``: spectral radius of the latent closed loop at z* and the sampled ball where V decreases.

Submodules are imported explicitly (``model``, ``metrics`` and ``train`` need no MuJoCo).
"""
