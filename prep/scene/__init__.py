"""The scene stage: what a whole scene needs, after every part is meshed (prep.scene.stage)."""
