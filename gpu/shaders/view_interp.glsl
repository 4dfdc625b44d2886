// 4-nearest interpolation ids and weights from a pair of cube maps (Meseth et al. 2003, 5.4).
// a = (id0, w0, id1, w1), b = (id2, w2, id3, w3), built by gpu/cubemap.py from btf.directions.nearest4,
// sampled with NEAREST filtering so the ids stay integers.  Used for the view (reflectance field ids) and,
// by the pca and raw hooks, for the measured light directions.
void interp4(samplerCube a, samplerCube b, vec3 dir, out ivec4 ids, out vec4 weights) {
    vec4 p = texture(a, dir);
    vec4 q = texture(b, dir);
    ids = ivec4(p.x + 0.5, p.z + 0.5, q.x + 0.5, q.z + 0.5);
    weights = vec4(p.y, p.w, q.y, q.w);
}
