"""Small shared utilities (atomic file writes, validation helpers)."""
