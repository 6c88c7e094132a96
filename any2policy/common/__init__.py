"""Small pieces every stage shares: user-facing errors, atomic file writes, logging, MuJoCo setup."""
