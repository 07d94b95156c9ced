// CPU kernel of the multiplane-image renderer: AVX2, the 8 pixels of a tile row at once.
//
// Same inputs, outputs and conventions as render_planes in pipeline/methods/mpi/render.py
// (the numba kernel, kept as the reference and the fallback where this one does not
// build): per TILE x TILE tile of target pixels, the planes front to back, each sampled
// through its homography (target pixel centres at +0.5 to plane pixel centres at +0.5;
// bilinear, transparent black outside the plane) from premultiplied RGBA uint8 texels,
// composited until a pixel's transmittance is below T_MIN; a plane is skipped for a
// whole tile where the tile's footprint on it holds no alpha (the summed-area table of
// its occupied blocks). With confidence planes, each pixel's composite is added with the
// weight times the planes' confidences averaged by their weights in the composite (plus
// CONF_FLOOR), and that weight to `wsum`; with a gate, the weight is also times the
// gate's pixel, and pixels whose gate is 0 are not drawn. `surest`, where given, keeps
// each drawn pixel's largest confidence (plus CONF_FLOOR; 1 without confidence planes).
//
// Why a second implementation: numba samples one pixel at a time, and every texel read
// waits on memory (a frame reads tens of megabytes of planes once). Here a tile row is one
// vector; each texel comes with its right neighbour in one 64-bit load (the planes carry
// a transparent border, so no sample reads outside them and none needs a bounds test);
// the next plane's footprint is prefetched while one is composited, and a tile's
// accumulator rows before its planes; and tiles are handed to threads dynamically.
//
// The texels are read with scalar loads, not AVX2 gathers, which are slow on AMD Zen 3
// (BENCHMARKS.md, "Render speed").
//
// Built by pipeline/methods/mpi/render_cpp.py (pipeline.native) with -ffast-math.

#include <cmath>
#include <cstdint>
#include <immintrin.h>

#include "parallel.h"

#if !defined(__AVX2__) || !defined(__FMA__)
#error "the MPI kernel needs AVX2 and FMA (the numba kernel renders elsewhere)"
#endif

namespace {

constexpr int TILE = 8;  // target pixels per side of a tile; a tile row is one __m256
constexpr int NPX = TILE * TILE;
constexpr float T_MIN = 1e-3f;
constexpr float CONF_FLOOR = 1e-3f;  // as CONF_FLOOR in render.py
constexpr int MAX_PLANES = 256;

struct Frame {
    const uint32_t* planes;      // (D, PH + 2, PW + 2) RGBA texels, R in the low byte,
                                 // premultiplied, with a transparent black border of one
    const int32_t* occupancy;    // (D, GH + 1, GW + 1) summed-area tables of occupied blocks
    const double* homographies;  // (D, 3, 3) target pixel -> plane pixel
    const double* num;           // (D,) plane i's z-depth at (u, v) is num[i] / (den . (u, v, 1))
    const double* den;           // (3,)
    const uint8_t* conf;         // (D, PH + 2, PW + 2) confidence bytes, bordered as the
                                 // texels, and 4 bytes of slack (under 2^31 bytes: 32-bit
                                 // offsets); nullptr: none
    const float* gate;           // (H, W) factor of each pixel's weight; nullptr: 1
    int64_t D, PH, PW, GH, GW, block, H, W;
    float weight;
    float* rgb;    // (H, W, 3) accumulated premultiplied colour
    float* cover;  // (H, W) accumulated coverage
    float* depth;  // (H, W) accumulated coverage x expected depth
    float* wsum;   // (H, W) accumulated weights
    float* surest; // (H, W) largest confidence drawn at each pixel; nullptr: not kept

    const uint32_t* plane(int64_t i) const { return planes + i * (PH + 2) * (PW + 2); }
};

// The plane pixels a tile samples, [x0, x1] x [y0, y1]; empty (x1 < x0) where unknown.
struct Footprint {
    int x0 = 0, y0 = 0, x1 = -1, y1 = -1;
};

// The smallest and the largest of a vector's 4 lanes.
inline double lane_min(__m256d a) {
    const __m128d m = _mm_min_pd(_mm256_castpd256_pd128(a), _mm256_extractf128_pd(a, 1));
    return _mm_cvtsd_f64(_mm_min_sd(m, _mm_unpackhi_pd(m, m)));
}

inline double lane_max(__m256d a) {
    const __m128d m = _mm_max_pd(_mm256_castpd256_pd128(a), _mm256_extractf128_pd(a, 1));
    return _mm_cvtsd_f64(_mm_max_sd(m, _mm_unpackhi_pd(m, m)));
}

// Whether plane i may hold alpha where the tile [xa, xb) x [ya, yb) sees it: false where
// the hull of the tile corners' images (all in front of the camera) misses the plane or
// covers only empty blocks; `fp` gets the hull. In double, as the numba kernel; the four
// corners as one vector, since a tile tests every plane.
bool tile_sees_plane(const Frame& f, int64_t i, int64_t xa, int64_t xb, int64_t ya, int64_t yb, Footprint& fp) {
    const double* h = f.homographies + 9 * i;
    fp = Footprint();
    // the four corners (xa, ya), (xb, ya), (xa, yb), (xb, yb), one per lane
    const __m256d u = _mm256_setr_pd(double(xa), double(xb), double(xa), double(xb));
    const __m256d v = _mm256_setr_pd(double(ya), double(ya), double(yb), double(yb));
    auto row = [&](int k) {  // row k / 3 of the homography applied to the corners
        return _mm256_fmadd_pd(_mm256_set1_pd(h[k]), u, _mm256_fmadd_pd(_mm256_set1_pd(h[k + 1]), v, _mm256_set1_pd(h[k + 2])));
    };
    const __m256d pz = row(6);
    // a corner behind the camera: the hull is not the footprint, sample the plane
    if (_mm256_movemask_pd(_mm256_cmp_pd(pz, _mm256_setzero_pd(), _CMP_GT_OQ)) != 0xf) return true;
    const __m256d inv = _mm256_div_pd(_mm256_set1_pd(1.0), pz), half = _mm256_set1_pd(0.5);
    const __m256d px = _mm256_fmsub_pd(row(0), inv, half), py = _mm256_fmsub_pd(row(3), inv, half);
    const double mnx = lane_min(px), mny = lane_min(py), mxx = lane_max(px), mxy = lane_max(py);
    if (mxx <= -1.0 || mxy <= -1.0 || mnx >= double(f.PW) || mny >= double(f.PH)) return false;
    // mnx, mny > -1 here: the block indices are never negative before the max
    const int64_t bx0 = std::max<int64_t>(0, (int64_t)std::floor(mnx) / f.block);
    const int64_t by0 = std::max<int64_t>(0, (int64_t)std::floor(mny) / f.block);
    const int64_t bx1 = std::min<int64_t>(f.GW, ((int64_t)std::floor(mxx) + 1) / f.block + 1);
    const int64_t by1 = std::min<int64_t>(f.GH, ((int64_t)std::floor(mxy) + 1) / f.block + 1);
    if (bx1 <= bx0 || by1 <= by0) return false;
    const int32_t* o = f.occupancy + i * (f.GH + 1) * (f.GW + 1);
    const int64_t s = f.GW + 1;
    if (o[by1 * s + bx1] - o[by0 * s + bx1] - o[by1 * s + bx0] + o[by0 * s + bx0] == 0) return false;
    fp.x0 = int(std::max(-1.0, std::floor(mnx)));
    fp.y0 = int(std::max(-1.0, std::floor(mny)));
    fp.x1 = int(std::min(double(f.PW), std::floor(mxx) + 1));
    fp.y1 = int(std::min(double(f.PH), std::floor(mxy) + 1));
    return true;
}

// Ask for the bordered plane's texels under a footprint before they are read.
void prefetch(const Frame& f, int64_t i, const Footprint& q) {
    const uint32_t* p = f.plane(i);
    const int64_t stride = f.PW + 2;
    for (int y = q.y0; y <= q.y1 + 1; ++y)
        for (int x = q.x0; x <= q.x1 + 1; x += 16) __builtin_prefetch(p + (y + 1) * stride + x + 1);
}

// Texel at[l] + add with its right neighbour, 8 bytes, for the 8 lanes l: lanes 0-3 in
// lo, 4-7 in hi.
inline void load_pairs(const uint32_t* base, const int32_t* at, int32_t add, __m256i& lo, __m256i& hi) {
    auto ld = [&](int l) {
        long long v;
        __builtin_memcpy(&v, base + at[l] + add, 8);
        return v;
    };
    lo = _mm256_setr_epi64x(ld(0), ld(1), ld(2), ld(3));
    hi = _mm256_setr_epi64x(ld(4), ld(5), ld(6), ld(7));
}

// The 4 bytes from byte at[l] + add of `base`, for the 8 lanes l.
inline __m256i load4(const uint8_t* base, const int32_t* at, int32_t add) {
    auto ld = [&](int l) {
        int v;
        __builtin_memcpy(&v, base + at[l] + add, 4);
        return v;
    };
    return _mm256_setr_epi32(ld(0), ld(1), ld(2), ld(3), ld(4), ld(5), ld(6), ld(7));
}

// Ask for a tile's rows of the accumulators (x in [xa, xa + TILE)) before they are
// written: they are written once per tile, after its planes, and would miss the cache.
void prefetch_accumulators(const Frame& f, int64_t xa, int64_t ya, int64_t yb) {
    for (int64_t y = ya; y < yb; ++y) {
        const int64_t q = y * f.W + xa;
        for (int c = 0; c < 3 * TILE; c += 16) __builtin_prefetch(f.rgb + 3 * q + c, 1);
        __builtin_prefetch(f.rgb + 3 * q + 3 * TILE - 1, 1);
        for (float* a : {f.cover, f.depth, f.wsum, f.surest})
            if (a) {
                __builtin_prefetch(a + q, 1);
                __builtin_prefetch(a + q + TILE - 1, 1);
            }
    }
}

// Texels lo = (4 x [texel, right neighbour]) of lanes 0-3 and hi of lanes 4-7 -> the
// 8 texels and the 8 right neighbours.
inline void split_pairs(__m256i lo, __m256i hi, __m256i& left, __m256i& right) {
    const __m256 a = _mm256_castsi256_ps(lo), b = _mm256_castsi256_ps(hi);
    left = _mm256_permute4x64_epi64(_mm256_castps_si256(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0))), _MM_SHUFFLE(3, 1, 2, 0));
    right = _mm256_permute4x64_epi64(_mm256_castps_si256(_mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1))), _MM_SHUFFLE(3, 1, 2, 0));
}

struct Bilinear {
    __m256 w00, w01, w10, w11;  // weights (0 for lanes that do not sample)
    __m256i t00, t01, t10, t11;  // texels at (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)

    // One channel (its byte at `shift` bits) interpolated.
    __m256 sample(int shift) const {
        const __m256i byte = _mm256_set1_epi32(255);
        const __m256i sh = _mm256_set1_epi32(shift);
        auto c = [&](__m256i t) { return _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srlv_epi32(t, sh), byte)); };
        __m256 s = _mm256_mul_ps(w00, c(t00));
        s = _mm256_fmadd_ps(w01, c(t01), s);
        s = _mm256_fmadd_ps(w10, c(t10), s);
        return _mm256_fmadd_ps(w11, c(t11), s);
    }
};

// A tile's composite: per pixel (row-major, TILE x TILE) the transmittance, the
// premultiplied colour, the sum of the planes' z-depths times their contributions, and
// the planes' confidences averaged by their contributions.
struct Composite {
    const float *T, *R, *G, *B, *Z, *C;
};

// Tile pixel p's composite, at image pixel (x, y), added to the accumulators.
void accumulate_pixel(const Frame& f, const Composite& t, int p, int64_t x, int64_t y) {
    const int64_t q = y * f.W + x;
    if (f.gate && !(f.gate[q] > 0.f)) return;
    const float c = 1.f - t.T[p];
    const float conf = f.conf ? t.C[p] + CONF_FLOOR : 1.f;
    const float w = f.weight * conf * (f.gate ? f.gate[q] : 1.f);
    if (f.surest) f.surest[q] = std::max(f.surest[q], conf);
    f.rgb[3 * q] += w * t.R[p];
    f.rgb[3 * q + 1] += w * t.G[p];
    f.rgb[3 * q + 2] += w * t.B[p];
    f.cover[q] += w * c;
    f.wsum[q] += w;
    const double d = f.den[0] * (double(x) + 0.5) + f.den[1] * (double(y) + 0.5) + f.den[2];
    if (c > 1e-6f && d > 0) f.depth[q] += float(w * t.Z[p] / d);
}

// Tile row r's composite, a whole row of TILE pixels from image pixel (xa, y), added to
// the accumulators as accumulate_pixel does pixel by pixel (closed pixels get weight 0,
// which adds nothing). Vectorized: pixel by pixel, the write-back took a large share of the
// kernel's time.
void accumulate_row(const Frame& f, const Composite& t, int r, int64_t xa, int64_t y) {
    const int64_t q = y * f.W + xa;
    const int o = r * TILE;
    const __m256 one = _mm256_set1_ps(1.f), zero = _mm256_setzero_ps();
    const __m256 c = _mm256_sub_ps(one, _mm256_load_ps(t.T + o));
    const __m256 conf = f.conf ? _mm256_add_ps(_mm256_load_ps(t.C + o), _mm256_set1_ps(CONF_FLOOR)) : one;
    __m256 w = _mm256_mul_ps(_mm256_set1_ps(f.weight), conf);
    __m256 open = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
    if (f.gate) {
        const __m256 g = _mm256_loadu_ps(f.gate + q);
        open = _mm256_cmp_ps(g, zero, _CMP_GT_OQ);
        w = _mm256_and_ps(open, _mm256_mul_ps(w, g));
    }
    if (f.surest) {
        const __m256 s = _mm256_loadu_ps(f.surest + q);
        _mm256_storeu_ps(f.surest + q, _mm256_blendv_ps(s, _mm256_max_ps(s, conf), open));
    }
    // R, G, B of the 8 pixels interleaved into the row's 24 floats: output float 8k + j
    // is channel (8k + j) % 3 of pixel (8k + j) / 3
    const __m256 r8 = _mm256_mul_ps(w, _mm256_load_ps(t.R + o)), g8 = _mm256_mul_ps(w, _mm256_load_ps(t.G + o)),
                 b8 = _mm256_mul_ps(w, _mm256_load_ps(t.B + o));
    const __m256i pixel[3] = {_mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2), _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5),
                              _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7)};
    const __m256i channel[3] = {_mm256_setr_epi32(0, 1, 2, 0, 1, 2, 0, 1), _mm256_setr_epi32(2, 0, 1, 2, 0, 1, 2, 0),
                                _mm256_setr_epi32(1, 2, 0, 1, 2, 0, 1, 2)};
    for (int k = 0; k < 3; ++k) {
        const __m256 is_g = _mm256_castsi256_ps(_mm256_cmpeq_epi32(channel[k], _mm256_set1_epi32(1)));
        const __m256 is_b = _mm256_castsi256_ps(_mm256_cmpeq_epi32(channel[k], _mm256_set1_epi32(2)));
        __m256 v = _mm256_permutevar8x32_ps(r8, pixel[k]);
        v = _mm256_blendv_ps(v, _mm256_permutevar8x32_ps(g8, pixel[k]), is_g);
        v = _mm256_blendv_ps(v, _mm256_permutevar8x32_ps(b8, pixel[k]), is_b);
        float* out = f.rgb + 3 * q + 8 * k;
        _mm256_storeu_ps(out, _mm256_add_ps(_mm256_loadu_ps(out), v));
    }
    _mm256_storeu_ps(f.cover + q, _mm256_fmadd_ps(w, c, _mm256_loadu_ps(f.cover + q)));
    _mm256_storeu_ps(f.wsum + q, _mm256_add_ps(_mm256_loadu_ps(f.wsum + q), w));
    // depth: w Z / d where the pixel is covered and d, the plane-depth denominator, is
    // positive; in double as accumulate_pixel
    const __m256 wz = _mm256_mul_ps(w, _mm256_load_ps(t.Z + o));
    const __m256d lane = _mm256_setr_pd(0.5, 1.5, 2.5, 3.5);
    const double d0 = f.den[0] * double(xa) + f.den[1] * (double(y) + 0.5) + f.den[2];
    const __m256d dx = _mm256_set1_pd(f.den[0]);
    const __m256d d_lo = _mm256_fmadd_pd(lane, dx, _mm256_set1_pd(d0));
    const __m256d d_hi = _mm256_fmadd_pd(_mm256_add_pd(lane, _mm256_set1_pd(4.0)), dx, _mm256_set1_pd(d0));
    const __m256 z_lo = _mm256_castps128_ps256(_mm256_cvtpd_ps(_mm256_div_pd(_mm256_cvtps_pd(_mm256_castps256_ps128(wz)), d_lo)));
    const __m256 z = _mm256_insertf128_ps(z_lo, _mm256_cvtpd_ps(_mm256_div_pd(_mm256_cvtps_pd(_mm256_extractf128_ps(wz, 1)), d_hi)), 1);
    const __m256 d_pos = _mm256_insertf128_ps(
        _mm256_castps128_ps256(_mm256_cvtpd_ps(d_lo)), _mm256_cvtpd_ps(d_hi), 1);
    const __m256 adds = _mm256_and_ps(_mm256_cmp_ps(c, _mm256_set1_ps(1e-6f), _CMP_GT_OQ), _mm256_cmp_ps(d_pos, zero, _CMP_GT_OQ));
    _mm256_storeu_ps(f.depth + q, _mm256_add_ps(_mm256_loadu_ps(f.depth + q), _mm256_and_ps(adds, z)));
}

void render_tile(const Frame& f, int64_t tile) {
    const int64_t ntx = (f.W + TILE - 1) / TILE;
    const int64_t xa = (tile % ntx) * TILE, ya = (tile / ntx) * TILE;
    const int64_t xb = std::min(f.W, xa + TILE), yb = std::min(f.H, ya + TILE);
    alignas(32) float T[NPX], R[NPX], G[NPX], B[NPX], Z[NPX], C[NPX];
    int row_live[TILE];  // pixels of each tile row still compositing
    int active = 0;
    for (int r = 0; r < TILE; ++r) {
        row_live[r] = 0;
        for (int l = 0; l < TILE; ++l) {
            const int p = r * TILE + l;
            // pixels outside the image, or closed by the gate, start (and stay) finished
            const bool inside = xa + l < xb && ya + r < yb && (!f.gate || f.gate[(ya + r) * f.W + xa + l] > 0.f);
            T[p] = inside ? 1.f : 0.f;
            R[p] = G[p] = B[p] = Z[p] = C[p] = 0.f;
            row_live[r] += inside;
        }
        active += row_live[r];
    }
    if (active == 0) return;  // a tile the gate closes
    prefetch_accumulators(f, xa, ya, yb);
    int64_t seen[MAX_PLANES];  // the planes this tile samples, found first for the prefetch
    Footprint footprints[MAX_PLANES];
    int n_seen = 0;
    for (int64_t i = 0; i < f.D; ++i)
        if (tile_sees_plane(f, i, xa, xb, ya, yb, footprints[n_seen])) seen[n_seen++] = i;

    const int stride = int(f.PW) + 2;  // of the bordered plane
    const __m256 lane = _mm256_setr_ps(0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f);
    const __m256 one = _mm256_set1_ps(1.f), zero = _mm256_setzero_ps(), minus_one = _mm256_set1_ps(-1.f);
    const __m256 half = _mm256_set1_ps(0.5f), t_min = _mm256_set1_ps(T_MIN), inv255 = _mm256_set1_ps(1.f / 255.f);
    const __m256 plane_w = _mm256_set1_ps(float(f.PW)), plane_h = _mm256_set1_ps(float(f.PH));
    const __m256i one_i = _mm256_set1_epi32(1), stride_i = _mm256_set1_epi32(stride);
    const __m256i byte = _mm256_set1_epi32(255);
    auto conf_lo = [&](__m256i v) { return _mm256_cvtepi32_ps(_mm256_and_si256(v, byte)); };
    auto conf_hi = [&](__m256i v) { return _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32(v, 8), byte)); };
    for (int j = 0; j < n_seen && active > 0; ++j) {
        const int64_t i = seen[j];
        const __m256i conf_offset = _mm256_set1_epi32(int(i * (f.PH + 2) * (f.PW + 2)));
        // a gated draw samples a few pixels of the tile: their whole footprints would be
        // read for nothing
        if (!f.gate && j + 1 < n_seen && footprints[j + 1].x1 >= footprints[j + 1].x0) prefetch(f, seen[j + 1], footprints[j + 1]);
        const double* h = f.homographies + 9 * i;
        const uint32_t* texels = f.plane(i);
        const __m256 zi = _mm256_set1_ps(float(f.num[i]));
        const __m256 h0 = _mm256_set1_ps(float(h[0])), h3 = _mm256_set1_ps(float(h[3])), h6 = _mm256_set1_ps(float(h[6]));
        for (int r = 0; r < TILE; ++r) {
            if (row_live[r] == 0) continue;
            // the homography's rows at the row's first pixel centre, stepped by column
            const double v = double(ya + r) + 0.5, u0 = double(xa) + 0.5;
            const __m256 ex = _mm256_fmadd_ps(lane, h0, _mm256_set1_ps(float(h[0] * u0 + h[1] * v + h[2])));
            const __m256 ey = _mm256_fmadd_ps(lane, h3, _mm256_set1_ps(float(h[3] * u0 + h[4] * v + h[5])));
            const __m256 ez = _mm256_fmadd_ps(lane, h6, _mm256_set1_ps(float(h[6] * u0 + h[7] * v + h[8])));
            float* Tr = T + r * TILE;
            const __m256 t = _mm256_load_ps(Tr);
            const __m256 inv = _mm256_div_ps(one, ez);
            const __m256 px = _mm256_fmsub_ps(ex, inv, half), py = _mm256_fmsub_ps(ey, inv, half);
            __m256 ok = _mm256_and_ps(_mm256_cmp_ps(t, t_min, _CMP_GE_OQ), _mm256_cmp_ps(ez, zero, _CMP_GT_OQ));
            ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(px, minus_one, _CMP_GT_OQ), _mm256_cmp_ps(py, minus_one, _CMP_GT_OQ)));
            ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(px, plane_w, _CMP_LT_OQ), _mm256_cmp_ps(py, plane_h, _CMP_LT_OQ)));
            if (_mm256_movemask_ps(ok) == 0) continue;
            // x0 in [-1, PW - 1] reads columns x0 + 1 and x0 + 2 of the bordered plane
            const __m256 sx = _mm256_and_ps(px, ok), sy = _mm256_and_ps(py, ok);
            const __m256 fx0 = _mm256_floor_ps(sx), fy0 = _mm256_floor_ps(sy);
            const __m256i k = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_add_epi32(_mm256_cvttps_epi32(fy0), one_i), stride_i),
                                               _mm256_add_epi32(_mm256_cvttps_epi32(fx0), one_i));
            const __m256 fx = _mm256_sub_ps(sx, fx0), fy = _mm256_sub_ps(sy, fy0);
            const __m256 live = _mm256_and_ps(one, ok);
            const __m256 gx = _mm256_sub_ps(one, fx), gy = _mm256_mul_ps(live, _mm256_sub_ps(one, fy)), ly = _mm256_mul_ps(live, fy);
            Bilinear b{_mm256_mul_ps(gx, gy), _mm256_mul_ps(fx, gy), _mm256_mul_ps(gx, ly), _mm256_mul_ps(fx, ly), {}, {}, {}, {}};
            alignas(32) int32_t at[TILE];
            _mm256_store_si256(reinterpret_cast<__m256i*>(at), k);
            __m256i lo, hi;
            load_pairs(texels, at, 0, lo, hi);
            split_pairs(lo, hi, b.t00, b.t01);
            load_pairs(texels, at, stride, lo, hi);
            split_pairs(lo, hi, b.t10, b.t11);
            const __m256 alpha = _mm256_mul_ps(b.sample(24), inv255);
            const __m256 hit = _mm256_cmp_ps(alpha, zero, _CMP_GT_OQ);
            if (_mm256_movemask_ps(hit) == 0) continue;
            const __m256 ts = _mm256_and_ps(hit, _mm256_mul_ps(t, inv255));
            float *Rr = R + r * TILE, *Gr = G + r * TILE, *Br = B + r * TILE, *Zr = Z + r * TILE;
            _mm256_store_ps(Rr, _mm256_fmadd_ps(ts, b.sample(0), _mm256_load_ps(Rr)));
            _mm256_store_ps(Gr, _mm256_fmadd_ps(ts, b.sample(8), _mm256_load_ps(Gr)));
            _mm256_store_ps(Br, _mm256_fmadd_ps(ts, b.sample(16), _mm256_load_ps(Br)));
            _mm256_store_ps(Zr, _mm256_fmadd_ps(_mm256_and_ps(hit, _mm256_mul_ps(t, alpha)), zi, _mm256_load_ps(Zr)));
            const __m256 t_next = _mm256_blendv_ps(t, _mm256_mul_ps(t, _mm256_sub_ps(one, alpha)), hit);
            _mm256_store_ps(Tr, t_next);
            if (f.conf) {
                // the plane's confidence, bilinear as its texels, weighted as its colour; a
                // 32-bit load at byte k holds texel k's and its right neighbour's
                alignas(32) int32_t cat[TILE];
                _mm256_store_si256(reinterpret_cast<__m256i*>(cat), _mm256_add_epi32(k, conf_offset));
                const __m256i c0 = load4(f.conf, cat, 0), c1 = load4(f.conf, cat, stride);
                __m256 cs = _mm256_mul_ps(b.w00, conf_lo(c0));
                cs = _mm256_fmadd_ps(b.w01, conf_hi(c0), cs);
                cs = _mm256_fmadd_ps(b.w10, conf_lo(c1), cs);
                cs = _mm256_fmadd_ps(b.w11, conf_hi(c1), cs);
                float* Cr = C + r * TILE;
                _mm256_store_ps(Cr, _mm256_fmadd_ps(_mm256_and_ps(hit, _mm256_mul_ps(t, alpha)), _mm256_mul_ps(cs, inv255),
                                                    _mm256_load_ps(Cr)));
            }
            const int ended = __builtin_popcount(_mm256_movemask_ps(_mm256_and_ps(hit, _mm256_cmp_ps(t_next, t_min, _CMP_LT_OQ))));
            row_live[r] -= ended;
            active -= ended;
        }
    }
    if (f.conf)  // the planes' confidences averaged by their weights in the composite
        for (int p = 0; p < NPX; ++p) {
            const float c = 1.f - T[p];
            C[p] = c > 1e-6f ? C[p] / c : 0.f;
        }
    const Composite tc{T, R, G, B, Z, C};
    for (int64_t y = ya; y < yb; ++y) {
        if (xb - xa == TILE) {
            accumulate_row(f, tc, int(y - ya), xa, y);
        } else {
            for (int64_t x = xa; x < xb; ++x) accumulate_pixel(f, tc, int((y - ya) * TILE + x - xa), x, y);
        }
    }
}

}  // namespace

// Returns 0, or -1 where D > MAX_PLANES (nothing drawn).
extern "C" int ibr_mpi_render(const uint32_t* planes, const int32_t* occupancy, const double* homographies,
                              const double* num, const double* den, const uint8_t* conf, const float* gate, int64_t D, int64_t PH,
                              int64_t PW, int64_t GH, int64_t GW, int64_t block, int64_t H, int64_t W, double weight,
                              int n_threads, float* rgb, float* cover, float* depth, float* wsum, float* surest) {
    if (D > MAX_PLANES) return -1;
    const Frame f{planes, occupancy, homographies, num, den, conf, gate, D, PH, PW, GH, GW, block, H, W, float(weight), rgb, cover, depth, wsum, surest};
    const int64_t n = ((W + TILE - 1) / TILE) * ((H + TILE - 1) / TILE);
    ibr::parallel_for(n, n_threads, [&](int64_t k, int) { render_tile(f, k); });
    return 0;
}
