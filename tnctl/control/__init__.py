"""Control on any batched model: the MPC and its QP, targets held at rest, the closed-loop controllers and
the hooks of adaptation."""
