// Viewer epilogue, appended by btfbench.gpu.webgl.to_es to the GLSL ES variant of btf.frag.glsl, whose own
// main() it renames btf_main().  With a float render target (EXT_color_buffer_float) the program writes linear
// radiance, as on the desktop, and the display pass applies exposure and sRGB.  Without one the page renders
// into RGBA8 and sets u_encode_exposure > 0: the radiance is scaled by it and sRGB-encoded here, before the
// 8-bit store (which would otherwise clip linear values and band the darks).
uniform float u_encode_exposure;

void main() {
    btf_main();
    if (u_encode_exposure > 0.0) out_colour.rgb = viewer_srgb_encode(out_colour.rgb * u_encode_exposure);
}
