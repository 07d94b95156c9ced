// CPU kernels of the Gaussian rasterizer, vectorized over the pixels of a tile row.
//
// Same conventions, inputs and outputs as pipeline/gs/raster_cpu.py (the numba kernels,
// kept as the fallback where no C++ compiler is present): pixel (row i, column j) is
// evaluated at (j + 0.5, i + 0.5); conic (a, b, c) is the inverse 2D covariance; per
// pixel, front to back, sigma = 0.5 (a dx^2 + c dy^2) + b dx dy with d = mean - pixel,
// alpha = min(0.99, opacity exp(-sigma)), skipped below 1/255 (or sigma < 0); compositing
// stops before the Gaussian that would take the transmittance below 1e-4.
//
// Why a second implementation: numba does not vectorize exp(), so its kernels test one
// pixel at a time. Here each Gaussian is evaluated on 8 pixels of a row at once with
// branch-free selects (`#pragma omp simd`, exp from glibc's vector math library), and
// tiles are handed to threads dynamically, the costliest first.
//
// Built by pipeline/gs/raster_cpp.py with g++ -O3 -march=native -ffast-math.

#include <cmath>

#include "parallel.h"

namespace {

using ibr::parallel_for;

constexpr int TILE = 16;
constexpr int NPX = TILE * TILE;
constexpr int LANES = 8;  // pixels of a row evaluated together

template <typename F>
struct Frame {
    const F* means2d;    // (N, 2) px
    const F* conics;     // (N, 3)
    const F* colors;     // (N, 3)
    const F* opacities;  // (N,)
    const int64_t* extents;  // (N, 2) box half-sizes in px (0 = culled)
    const F* background;     // (3,)
    const int64_t* offsets;  // (n_tiles + 1,)
    const int32_t* ids;      // (M,)
    const int64_t* order;    // (n_tiles,) tiles in the order they are handed out
    int64_t n_tiles, width, height, tiles_x;
};

// In-tile pixel rectangle [x_lo, x_hi) x [y_lo, y_hi) whose centres lie in the Gaussian's
// box; computed in double like the numba kernels (there int64 extents promote to float64).
inline void pixel_rect(double mx, double my, int64_t ex, int64_t ey, int64_t tx, int64_t ty,
                       int& x_lo, int& x_hi, int& y_lo, int& y_hi) {
    x_lo = (int)std::max<int64_t>(0, (int64_t)std::ceil(mx - ex - 0.5) - tx * TILE);
    x_hi = (int)std::min<int64_t>(TILE, (int64_t)std::floor(mx + ex - 0.5) + 1 - tx * TILE);
    y_lo = (int)std::max<int64_t>(0, (int64_t)std::ceil(my - ey - 0.5) - ty * TILE);
    y_hi = (int)std::min<int64_t>(TILE, (int64_t)std::floor(my + ey - 0.5) + 1 - ty * TILE);
}

// The columns [lo, hi) of a tile row (its pixel centres dy below the mean, the tile's
// first column at x0) where sigma may be at most sig_max: the row's chord of the ellipse
// sigma = sig_max, widened by a pixel for rounding, within [x_lo, x_hi). Pixels outside it
// are not hit, so skipping them changes nothing.
template <typename F>
inline void row_span(F mx, F ca, F cb, F cc, F dy, F sig_max, double x0, int x_lo, int x_hi, int& lo, int& hi) {
    const double disc = double(cb) * cb * dy * dy - double(ca) * (double(cc) * dy * dy - 2.0 * sig_max);
    if (!(disc >= 0.0) || !(ca > 0)) {  // no chord (or a degenerate conic: keep the box)
        lo = ca > 0 ? x_hi : x_lo;
        hi = x_hi;
        return;
    }
    const double r = std::sqrt(disc);
    // sigma(dx) = 0.5 ca dx^2 + cb dy dx + 0.5 cc dy^2 <= sig_max for dx in [d_lo, d_hi];
    // the pixel centre is at u = mx - dx
    const double d_lo = (-double(cb) * dy - r) / ca, d_hi = (-double(cb) * dy + r) / ca;
    lo = std::max(x_lo, (int)std::floor(double(mx) - d_hi - 0.5 - x0) - 1);
    hi = std::min(x_hi, (int)std::ceil(double(mx) - d_lo - 0.5 - x0) + 2);
}

template <typename F>
void forward_tile(const Frame<F>& f, const F* depths, int64_t tile, F* image, F* t_final,
                  int64_t* last, F* depth_sum) {
    const F a_max = F(0.99), a_min = F(1.0 / 255.0), t_min = F(1e-4), half = F(0.5), one = F(1);
    const int64_t ty = tile / f.tiles_x, tx = tile % f.tiles_x;
    alignas(64) F T[NPX], acc_r[NPX], acc_g[NPX], acc_b[NPX], acc_z[NPX], live[NPX], pu[TILE];
    alignas(64) int32_t end[NPX];
    // live pixels per 8-pixel chunk of a row: chunks whose pixels have all stopped are
    // skipped (in opaque regions most are, long before the tile list ends)
    int chunk_live[NPX / LANES] = {0};
    const int64_t start = f.offsets[tile], stop = f.offsets[tile + 1];
    int n_active = 0;
    for (int px = 0; px < TILE; ++px) pu[px] = F(tx * TILE + px) + half;
    for (int p = 0; p < NPX; ++p) {
        const int64_t x = tx * TILE + p % TILE, y = ty * TILE + p / TILE;
        const bool inside = x < f.width && y < f.height;
        T[p] = one;
        acc_r[p] = acc_g[p] = acc_b[p] = acc_z[p] = F(0);
        live[p] = inside ? one : F(0);
        end[p] = (int32_t)start;
        n_active += inside;
        chunk_live[p / LANES] += inside;
    }
    for (int64_t e = start; e < stop && n_active > 0; ++e) {
        const int32_t g = f.ids[e];
        const F mx = f.means2d[2 * g], my = f.means2d[2 * g + 1];
        const F ca = f.conics[3 * g], cb = f.conics[3 * g + 1], cc = f.conics[3 * g + 2];
        const F op = f.opacities[g];
        const F cr = f.colors[3 * g], cg = f.colors[3 * g + 1], cbl = f.colors[3 * g + 2];
        const F gz = depths[g];
        const F sig_max = op > 0 ? std::log(op / a_min) : -one;
        int x_lo, x_hi, y_lo, y_hi;
        pixel_rect(mx, my, f.extents[2 * g], f.extents[2 * g + 1], tx, ty, x_lo, x_hi, y_lo, y_hi);
        if (x_lo >= x_hi || y_lo >= y_hi) continue;
        const int32_t e_next = (int32_t)(e + 1);
        for (int py = y_lo; py < y_hi; ++py) {
            const F dy = my - (F(ty * TILE + py) + half);
            int r_lo, r_hi;
            row_span(mx, ca, cb, cc, dy, sig_max, double(tx * TILE), x_lo, x_hi, r_lo, r_hi);
            for (int c0 = (r_lo / LANES) * LANES; c0 < r_hi; c0 += LANES) {
                const int base = py * TILE + c0;
                if (chunk_live[base / LANES] == 0) continue;
                int ended = 0;
#pragma omp simd reduction(+ : ended)
                for (int l = 0; l < LANES; ++l) {
                    const int px = c0 + l, p = base + l;
                    const F dx = mx - pu[px];
                    const F sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
                    const F alpha = std::min(a_max, op * std::exp(-std::max(sigma, F(0))));
                    // & not &&: no branches in the vectorized loop
                    const bool hit = (px >= x_lo) & (px < x_hi) & (live[p] != 0) & (sigma >= 0) &
                                     (sigma <= sig_max) & (alpha >= a_min);
                    const F t_next = T[p] * (one - alpha);
                    const bool stops = hit & (t_next < t_min);
                    const bool adds = hit & (t_next >= t_min);
                    const F w = adds ? alpha * T[p] : F(0);
                    acc_r[p] += w * cr;
                    acc_g[p] += w * cg;
                    acc_b[p] += w * cbl;
                    acc_z[p] += w * gz;
                    T[p] = adds ? t_next : T[p];
                    end[p] = adds ? e_next : end[p];
                    live[p] = stops ? F(0) : live[p];
                    ended += stops ? 1 : 0;
                }
                n_active -= ended;
                chunk_live[base / LANES] -= ended;
            }
        }
    }
    for (int p = 0; p < NPX; ++p) {
        const int64_t x = tx * TILE + p % TILE, y = ty * TILE + p / TILE;
        if (x >= f.width || y >= f.height) continue;
        const int64_t q = y * f.width + x;
        image[3 * q] = acc_r[p] + T[p] * f.background[0];
        image[3 * q + 1] = acc_g[p] + T[p] * f.background[1];
        image[3 * q + 2] = acc_b[p] + T[p] * f.background[2];
        t_final[q] = T[p];
        last[q] = end[p];
        depth_sum[q] = acc_z[p];
    }
}

// Per-Gaussian gradient slots in a thread's buffer: mean (2), conic (3), colour (3), opacity.
constexpr int GRADS = 9;

template <typename F>
void backward_tile(const Frame<F>& f, int64_t tile, const F* t_final, const int64_t* last,
                   const F* v_image, const F* v_alpha, double* grads) {
    const int64_t start = f.offsets[tile], stop = f.offsets[tile + 1];
    if (stop == start) return;
    const F a_max = F(0.99), a_min = F(1.0 / 255.0), half = F(0.5), one = F(1), zero = F(0);
    const int64_t ty = tile / f.tiles_x, tx = tile % f.tiles_x;
    alignas(64) F T[NPX], tf[NPX], S_r[NPX], S_g[NPX], S_b[NPX], gC_r[NPX], gC_g[NPX], gC_b[NPX], gA[NPX], pu[TILE];
    alignas(64) int32_t end[NPX];
    const F bg_r = f.background[0], bg_g = f.background[1], bg_b = f.background[2];
    int64_t max_end = start;
    for (int px = 0; px < TILE; ++px) pu[px] = F(tx * TILE + px) + half;
    for (int p = 0; p < NPX; ++p) {
        const int64_t x = tx * TILE + p % TILE, y = ty * TILE + p / TILE;
        S_r[p] = S_g[p] = S_b[p] = zero;
        if (x < f.width && y < f.height) {
            const int64_t q = y * f.width + x;
            T[p] = tf[p] = t_final[q];
            end[p] = (int32_t)last[q];
            gC_r[p] = v_image[3 * q];
            gC_g[p] = v_image[3 * q + 1];
            gC_b[p] = v_image[3 * q + 2];
            gA[p] = v_alpha[q];
            max_end = std::max<int64_t>(max_end, last[q]);
        } else {
            T[p] = one;
            tf[p] = gC_r[p] = gC_g[p] = gC_b[p] = gA[p] = zero;
            end[p] = (int32_t)start;  // outside the image: no entry is used
        }
    }
    // the last entry any pixel of each 8-pixel chunk of a row composited: chunks whose
    // pixels all stopped in front of an entry are skipped for it
    int32_t chunk_end[NPX / LANES];
    for (int c = 0; c < NPX / LANES; ++c) {
        int32_t m = (int32_t)start;
        for (int l = 0; l < LANES; ++l) m = std::max(m, end[c * LANES + l]);
        chunk_end[c] = m;
    }
    for (int64_t e = max_end - 1; e >= start; --e) {
        const int32_t g = f.ids[e];
        const F mx = f.means2d[2 * g], my = f.means2d[2 * g + 1];
        const F ca = f.conics[3 * g], cb = f.conics[3 * g + 1], cc = f.conics[3 * g + 2];
        const F op = f.opacities[g];
        const F cr = f.colors[3 * g], cg = f.colors[3 * g + 1], cbl = f.colors[3 * g + 2];
        const F sig_max = op > 0 ? std::log(op / a_min) : -one;
        int x_lo, x_hi, y_lo, y_hi;
        pixel_rect(mx, my, f.extents[2 * g], f.extents[2 * g + 1], tx, ty, x_lo, x_hi, y_lo, y_hi);
        if (x_lo >= x_hi || y_lo >= y_hi) continue;
        const int32_t ei = (int32_t)e;
        // per-lane partial sums, reduced once per entry (not once per chunk)
        alignas(64) F acc[GRADS][LANES] = {};
        for (int py = y_lo; py < y_hi; ++py) {
            const F dy = my - (F(ty * TILE + py) + half);
            int r_lo, r_hi;
            row_span(mx, ca, cb, cc, dy, sig_max, double(tx * TILE), x_lo, x_hi, r_lo, r_hi);
            for (int c0 = (r_lo / LANES) * LANES; c0 < r_hi; c0 += LANES) {
                const int base = py * TILE + c0;
                if (ei >= chunk_end[base / LANES]) continue;
#pragma omp simd
                for (int l = 0; l < LANES; ++l) {
                    const int px = c0 + l, p = base + l;
                    const F dx = mx - pu[px];
                    const F sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
                    const F gauss = std::exp(-std::max(sigma, zero));
                    const F raw = op * gauss;
                    const F alpha = std::min(a_max, raw);
                    const bool hit = (px >= x_lo) & (px < x_hi) & (ei < end[p]) & (sigma >= 0) &
                                     (sigma <= sig_max) & (alpha >= a_min);
                    const F ra = one / (one - alpha);
                    const F Ti = T[p] * ra;  // transmittance in front of this Gaussian
                    const F w = hit ? alpha * Ti : zero;
                    acc[5][l] += w * gC_r[p];
                    acc[6][l] += w * gC_g[p];
                    acc[7][l] += w * gC_b[p];
                    const F dC_r = Ti * cr - (S_r[p] + tf[p] * bg_r) * ra;
                    const F dC_g = Ti * cg - (S_g[p] + tf[p] * bg_g) * ra;
                    const F dC_b = Ti * cbl - (S_b[p] + tf[p] * bg_b) * ra;
                    const F v_al = gC_r[p] * dC_r + gC_g[p] * dC_g + gC_b[p] * dC_b + gA[p] * tf[p] * ra;
                    S_r[p] += w * cr;
                    S_g[p] += w * cg;
                    S_b[p] += w * cbl;
                    T[p] = hit ? Ti : T[p];
                    // alpha clamped at 0.99 passes no gradient to opacity or sigma
                    const F v_alm = (hit & (raw < a_max)) ? v_al : zero;
                    acc[8][l] += v_alm * gauss;
                    const F v_sig = -v_alm * alpha;
                    acc[0][l] += v_sig * (ca * dx + cb * dy);
                    acc[1][l] += v_sig * (cb * dx + cc * dy);
                    acc[2][l] += v_sig * half * dx * dx;
                    acc[3][l] += v_sig * dx * dy;
                    acc[4][l] += v_sig * half * dy * dy;
                }
            }
        }
        double* out = grads + (int64_t)GRADS * g;
        for (int k = 0; k < GRADS; ++k) {
            F sum = 0;
            for (int l = 0; l < LANES; ++l) sum += acc[k][l];
            out[k] += sum;
        }
    }
}

template <typename F>
Frame<F> make_frame(const F* means2d, const F* conics, const F* colors, const F* opacities,
                    const int64_t* extents, const F* background, const int64_t* offsets,
                    const int32_t* ids, const int64_t* order, int64_t n_tiles, int64_t width,
                    int64_t height, int64_t tiles_x) {
    return Frame<F>{means2d, conics, colors, opacities, extents, background, offsets, ids, order,
                    n_tiles, width, height, tiles_x};
}

template <typename F>
void forward(const Frame<F>& f, const F* depths, int n_threads, F* image, F* t_final,
             int64_t* last, F* depth_sum) {
    parallel_for(f.n_tiles, n_threads, [&](int64_t k, int) {
        forward_tile(f, depths, f.order[k], image, t_final, last, depth_sum);
    });
}

// grads: (n_threads, N, 9) doubles, zeroed by the caller; summed over threads by the caller.
template <typename F>
void backward(const Frame<F>& f, int64_t n, const F* t_final, const int64_t* last,
              const F* v_image, const F* v_alpha, int n_threads, double* grads) {
    parallel_for(f.n_tiles, n_threads, [&](int64_t k, int thread) {
        backward_tile(f, f.order[k], t_final, last, v_image, v_alpha, grads + (int64_t)thread * n * GRADS);
    });
}


}  // namespace

#define IBR_EXPORT(F, SUFFIX)                                                                     \
    extern "C" void ibr_forward_##SUFFIX(                                                         \
        const F* means2d, const F* conics, const F* colors, const F* opacities, const F* depths, \
        const int64_t* extents, const F* background, const int64_t* offsets, const int32_t* ids, \
        const int64_t* order, int64_t n_tiles, int64_t width, int64_t height, int64_t tiles_x,   \
        int n_threads, F* image, F* t_final, int64_t* last, F* depth_sum) {                      \
        forward(make_frame(means2d, conics, colors, opacities, extents, background, offsets,    \
                           ids, order, n_tiles, width, height, tiles_x),                         \
                depths, n_threads, image, t_final, last, depth_sum);                            \
    }                                                                                            \
    extern "C" void ibr_backward_##SUFFIX(                                                        \
        const F* means2d, const F* conics, const F* colors, const F* opacities,                  \
        const int64_t* extents, const F* background, const int64_t* offsets, const int32_t* ids, \
        const int64_t* order, int64_t n_tiles, int64_t width, int64_t height, int64_t tiles_x,   \
        int64_t n, const F* t_final, const int64_t* last, const F* v_image, const F* v_alpha,   \
        int n_threads, double* grads) {                                                          \
        backward(make_frame(means2d, conics, colors, opacities, extents, background, offsets,   \
                            ids, order, n_tiles, width, height, tiles_x),                        \
                 n, t_final, last, v_image, v_alpha, n_threads, grads);                         \
    }

IBR_EXPORT(float, f32)
IBR_EXPORT(double, f64)
