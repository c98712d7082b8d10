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

void main() {
    Surface s = surface();
    float NoV = max(dot(s.N, s.V), MIN_NOV);
    vec3 Lo = u_ambient;
    for (int i = 0; i < u_num_lights; ++i) {
        vec3 L, Li;
        if (!lightAt(i, s.P, L, Li)) continue;
        float NoL = dot(s.N, L);
        if (NoL <= 0.0) continue;            // below the horizon: skipped before H is formed
        Lo += u_diffuse / PI * Li * NoL;
        vec3 h = L + s.V;
        if (dot(h, h) < 1e-12) continue;     // L = -V: no half vector (and no reflection)
        vec3 H = normalize(h);
        float NoH = dot(s.N, H);
        float VoH = clamp(dot(s.V, H), MIN_VOH, 1.0);
        float D = D_ndfTexture(u_ndf, u_ndf_scale, dot(H, s.T), dot(H, s.B), NoH);
        Lo += ndfSpecular(u_specular, u_f0, Li, D, NoH, NoV, NoL, VoH);
    }
    o_color = vec4(Lo, 1.0);
}
