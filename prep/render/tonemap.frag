// prep/render/tonemap.frag: linear radiance -> display. exposure, then the ACES filmic curve
// as fitted by Narkowicz 2015, x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14) clamped to
// [0, 1], per channel, then the sRGB transfer function (IEC 61966-2-1). reference.tonemap is
// the same in numpy.
//
// In:  u_image, the MSAA-resolved linear radiance (RGBA32F), alpha = coverage.
// Out: sRGB-encoded colour in [0, 1], composited over u_background (already display-encoded).
in vec2 v_st;
uniform sampler2D u_image;
uniform float u_exposure;
uniform vec4 u_background;   // sRGB-encoded RGB, alpha
layout(location = 0) out vec4 o_color;

vec3 acesFit(vec3 x) {
    return clamp(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}

vec3 srgbEncode(vec3 c) {
    // c in [0, 1] after acesFit: pow of a non-negative base only.
    return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

void main() {
    vec4 src = texture(u_image, v_st);
    float a = clamp(src.a, 0.0, 1.0);
    // The resolve averaged radiance over a cleared (0, 0, 0, 0) background: edge pixels hold
    // coverage-weighted radiance. Divide it out before the curve, blend after it.
    vec3 lin = a > 0.0 ? src.rgb / a : vec3(0.0);
    vec3 c = srgbEncode(acesFit(max(lin, 0.0) * u_exposure));
    o_color = vec4(mix(u_background.rgb, c, a), max(a, u_background.a));
}
