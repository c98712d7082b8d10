// prep/render/ndf.frag: brushed metal, the NDF shader (Kautz, Daubert, Seidel 2002, after
// Torrance-Sparrow), per pixel, exactly as prep/schema/PREP_materials_shading.md "ndf":
//
//   L_o = k_a + sum over lights with N.L > 0 of
//         k_d / pi * L_i (N.L) + k_s * L_i * G * F * D(H) / (pi (N.V))
//
// In:  surface.glsl's inputs; the material's uniforms below. Out: o_color, linear radiance.

uniform sampler2D u_ndf;      // D / scale, linear, indexed by (H.T, H.B) mapped to [0, 1]
uniform float u_ndf_scale;    // per steradian
uniform vec3 u_f0;
uniform vec3 u_ambient;       // k_a
uniform vec3 u_diffuse;       // k_d
uniform vec3 u_specular;      // k_s

struct Pixel {
    float NoV;                // >= MIN_NOV
};

// One light (lightloop.glsl): the diffuse term always, the specular lobe where H exists.
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    Lo += u_diffuse / PI * l.Li * l.NoL;
    if (!l.hasH) return;                 // L = -V: no half vector (and no reflection)
    float NoH = dot(s.N, l.H);
    float VoH = clamp(dot(s.V, l.H), MIN_VOH, 1.0);
    float D = D_ndfTexture(u_ndf, u_ndf_scale, dot(l.H, s.T), dot(l.H, s.B), NoH);
    Lo += ndfSpecular(u_specular, u_f0, l.Li, D, NoH, px.NoV, l.NoL, VoH);
}

#include "lightloop.glsl"

void main() {
    Surface s = surface();
    Pixel px;
    px.NoV = max(dot(s.N, s.V), MIN_NOV);
    vec3 Lo = u_ambient;
    lightLoop(s, px, Lo);
    o_color = vec4(Lo, 1.0);
}
