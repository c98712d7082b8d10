// prep/render/library.glsl: the terms that the shader library's chrome, glass and lamp shaders
// share (included by chrome.frag, glass.frag and lamp.frag, after brdf.glsl and surface.glsl):
// the isotropic GGX lobe, the index of refraction's Fresnel reflectance, refraction and the
// environment look-up.
//
// In:  unit vectors in world space (N, V, H, L as brdf.glsl names them), dot products NoL,
//      NoV, NoH, VoH; roughness as glTF's roughnessFactor; radiance in linear RGB.
// Out: linear radiance or unitless factors. prep/render/reference.py, section
//      "library.glsl", is the numpy twin, function by function in this order.

// Roughness as pbr.frag takes it: clamped to [0.03, 1] (roughness -> 0 makes D a delta,
// undefined in float32); the GGX alpha is its square (Burley 2012, "perceptual roughness").
float ggxRoughness(float roughness) {
    return clamp(roughness, 0.03, 1.0);
}

// Isotropic GGX / Trowbridge-Reitz distribution (Walter, Marschner, Li, Torrance 2007, eq. 33):
//   D(H) = a^2 / (pi ((N.H)^2 (a^2 - 1) + 1)^2)
// with (N.H)^2 (a^2 - 1) + 1 = (N.H)^2 a^2 + (1 - (N.H)^2) and 1 - (N.H)^2 = |N x H|^2
// (NxH2, from the cross product): the subtraction 1 - (N.H)^2 loses all of float32's digits
// at the peak of a sharp lobe, the cross product none. d >= a^2 >= 0.03^4 > 0.
float D_ggx(float NoH, float NxH2, float a) {
    float a2 = a * a;
    float d = NoH * NoH * a2 + NxH2;
    return a2 / (PI * d * d);
}

// Height-correlated Smith visibility for GGX (Heitz 2014, eq. 99, with the BRDF's
// 1 / (4 N.V N.L) folded in): V = 0.5 / (N.L sqrt((N.V)^2 (1 - a^2) + a^2)
//                                      + N.V sqrt((N.L)^2 (1 - a^2) + a^2)).
// NoV >= MIN_NOV (caller clamps), NoL > 0 (the light loop); the 1e-8 as pbr.frag's.
float V_smithGGXCorrelated(float NoV, float NoL, float a) {
    float a2 = a * a;
    float gv = NoL * sqrt(NoV * NoV * (1.0 - a2) + a2);
    float gl = NoV * sqrt(NoL * NoL * (1.0 - a2) + a2);
    return 0.5 / max(gv + gl, 1e-8);
}

// One light's GGX specular reflection, the cosine included (glTF 2.0 Appendix B,
// specular_brdf): D(H) V F_schlick(f0, V.H) L_i (N.L). N.H clamped to [0, 1], V.H to
// [MIN_VOH, 1] as brdf.glsl does; H exists (the caller checked hasH).
vec3 ggxLobe(vec3 f0, vec3 N, vec3 V, vec3 H, vec3 Li, float NoL, float NoV, float a) {
    float NoH = clamp(dot(N, H), 0.0, 1.0);
    vec3 NxH = cross(N, H);
    float VoH = clamp(dot(V, H), MIN_VOH, 1.0);
    return D_ggx(NoH, dot(NxH, NxH), a) * V_smithGGXCorrelated(NoV, NoL, a) * F_schlick(f0, VoH) * Li * NoL;
}

// Reflectance at normal incidence of a dielectric of index `ior` in air (Fresnel's equations
// at 0 degrees; KHR_materials_ior): f0 = ((ior - 1) / (ior + 1))^2, 0.04 for glTF's 1.5.
float f0FromIor(float ior) {
    float r = (ior - 1.0) / (ior + 1.0);
    return r * r;
}

// The direction light travels inside after entering through N from the viewer's side:
// refract(-V, N, 1 / ior) (Snell's law, GLSL's refract). Entering a denser medium
// (ior >= 1, eta <= 1) it always exists; for total internal reflection (only with ior < 1,
// which the loader prevents) GLSL returns a zero vector, and the mirror direction stands in.
vec3 refractedDirection(vec3 N, vec3 V, float ior) {
    vec3 t = refract(-V, N, 1.0 / ior);
    return dot(t, t) > 1e-12 ? t : reflect(-V, N);
}

// The environment's linear radiance along direction d at mip level lod (0: the finest).
// d is never zero: reflect and refractedDirection of unit vectors are unit vectors.
vec3 envRadiance(samplerCube env, vec3 d, float lod) {
    return textureLod(env, d, lod).rgb;
}
