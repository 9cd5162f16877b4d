"""Core tracking package: data, vision, model, estimation, tracking (see DESIGN in README)."""
