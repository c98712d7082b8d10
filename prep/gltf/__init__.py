"""glTF 2.0: the writer, and the Khronos validator harness (its npm package in `validator/`).
"""
