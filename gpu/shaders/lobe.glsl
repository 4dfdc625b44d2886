// Overflow-safe lobe power max(d, 0)^n (klobe eq. 1, Lafortune lobes).  The paper reports single black or
// white pixels from floating-point overflow for high exponents, more often with 16-bit floats; evaluating
// the power in the log domain with a bounded exponent keeps every value finite and below the half-float
// maximum (exp(11) ~ 6e4 < 65504), whatever the stored precision of d and n.  d <= 0 gives exactly 0.
// The CPU reference (gpu/reference.py, safe_pow) uses the same bound.
const float LOBE_MAX_LOG = 11.0;

float safe_pow(float d, float n) {
    return d > 0.0 ? exp(min(n * log(d), LOBE_MAX_LOG)) : 0.0;
}
