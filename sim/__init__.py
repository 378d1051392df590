"""The driving world: scenarios, routes, cameras, scoring, and the privileged expert.

`sim` imports nothing from the rest of HiL-OBC Lab. Importing it does no work; worlds are built
explicitly with :class:`sim.world.World`.
"""
