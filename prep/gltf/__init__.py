"""glTF 2.0: the writer (`write`), the reader that validates before anything draws (`read`),
the constants and extension keys both share (`codes`), and the Khronos validator harness
(`validate`, its npm package in `validator/`).
"""
