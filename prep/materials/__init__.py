"""Materials: the presets, the rules that assign them to CAD faces, what each needs from the
mesh, and the procedural textures they embed.
"""
