"""MJX tabletop world, functional env core, gymnasium wrappers (and the renderer, by the render agent)."""
