"""MonoForce."""
