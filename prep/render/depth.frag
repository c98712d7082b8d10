// prep/render/depth.frag: the depth pre-pass. Writes depth only (colour writes are masked),
// so the shading pass runs each pixel's expensive shader once, for the front-most surface.
void main() {}
