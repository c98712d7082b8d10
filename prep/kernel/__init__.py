"""The only code that speaks OpenCASCADE (OCP): read STEP/IGES, sew B-reps, mesh and measure
against the exact surfaces, and evaluate those surfaces for the mesh stages.

`formats` (sniffing and finding CAD files) imports no OCP, so a batch's parent can use it.
"""
