"""What people look at: rerun recordings (entity paths, blueprints, events, properties) and figures (PNG + PDF)."""
