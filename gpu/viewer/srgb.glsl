// Exact sRGB transfer (IEC 61966-2-1), the same as btfbench.data.colour.srgb_encode (colour-science):
// linear clipped to [0, 1]; 12.92 L up to L = 0.0031308, 1.055 L^(1/2.4) - 0.055 above.  Never pow(2.2).
vec3 viewer_srgb_encode(vec3 linear_rgb) {
    vec3 c = clamp(linear_rgb, 0.0, 1.0);
    vec3 lo = 12.92 * c;
    vec3 hi = 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055;
    return mix(hi, lo, vec3(lessThanEqual(c, vec3(0.0031308))));
}
