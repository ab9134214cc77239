"""Peer systems measured side by side with vocabtree (optional; never runtime dependencies)."""
