"""Mesh stages over numpy arrays, no OCP: the `Part` data model, coincident vertices and edge
counts, mesh healing, conforming splits, texture coordinates, tangent frames, levels of detail.
"""
