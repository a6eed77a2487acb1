"""One-off measurements kept because docs/performance.md cites them (see README.md here)."""
