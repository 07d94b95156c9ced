// EWA projection of 3D Gaussians to 2D, forward and hand-written backward, one Gaussian
// at a time, parallel over chunks of Gaussians.
//
// pipeline/gs/projection.py is the definition (torch, differentiated by autograd) and
// the reference the tests hold this to; conventions there: OpenCV camera axes,
// world-to-camera viewmat, K in pixels with pixel centres at +0.5, quaternions (w, x, y, z)
// of any norm, the Jacobian's point clamped to the field of view plus 30 %, 0.3 px^2
// dilation, extents = per-axis 3 sigma box (less where opacity makes alpha < 1/255).
//
// Compiled without -ffast-math (unlike composite.cpp): the culling tests must see NaN and
// infinity for what they are.

#include <cmath>

#include "parallel.h"

namespace {

using ibr::parallel_for;

constexpr double DILATION = 0.3;  // px^2 on the 2D covariance's diagonal

template <typename F>
struct Camera {
    F R[9], t[3];  // world-to-camera rotation (row-major) and translation
    F fx, fy, cx, cy;
    F lim_x_lo, lim_x_hi, lim_y_lo, lim_y_hi;  // clamp of x/z, y/z for the Jacobian
    int64_t width, height;
    F near;
};

template <typename F>
Camera<F> make_camera(const F* viewmat, const F* K, int64_t width, int64_t height, F near) {
    Camera<F> c;
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) c.R[3 * i + j] = viewmat[4 * i + j];
        c.t[i] = viewmat[4 * i + 3];
    }
    c.fx = K[0];
    c.fy = K[4];
    c.cx = K[2];
    c.cy = K[5];
    c.lim_x_lo = -(c.cx / c.fx + F(0.3) * width / c.fx);
    c.lim_x_hi = (width - c.cx) / c.fx + F(0.3) * width / c.fx;
    c.lim_y_lo = -(c.cy / c.fy + F(0.3) * height / c.fy);
    c.lim_y_hi = (height - c.cy) / c.fy + F(0.3) * height / c.fy;
    c.width = width;
    c.height = height;
    c.near = near;
    return c;
}

// Everything the forward computes for one Gaussian, kept for the backward.
template <typename F>
struct Projected {
    F pc[3];        // camera-space mean
    F zs;           // z where z > near, else 1
    bool in_front;  // z > near
    bool clamp_x, clamp_y;
    F u_c, v_c;     // clamped x/z, y/z
    F tx, ty;
    F q[4], qnorm;  // normalized quaternion (w, x, y, z) and the norm it was divided by
    F Rq[9];        // rotation of the Gaussian
    F M[9];         // Rq diag(s)
    F C[9];         // camera-space covariance R (M M^T) R^T
    F J[6];         // 2x3 Jacobian, row-major
    F a, b, c;      // 2D covariance with the dilation
    F det_s;        // a c - b^2 where valid, else 1
    bool valid;     // in front and det > 0
};

template <typename F>
inline void project_one(const Camera<F>& cam, const F* m, const F* quat, const F* s, Projected<F>& P) {
    const F* R = cam.R;
    for (int i = 0; i < 3; ++i) P.pc[i] = R[3 * i] * m[0] + R[3 * i + 1] * m[1] + R[3 * i + 2] * m[2] + cam.t[i];
    const F x = P.pc[0], y = P.pc[1], z = P.pc[2];
    P.in_front = z > cam.near;
    P.zs = P.in_front ? z : F(1);
    const F zs = P.zs;
    const F u = x / zs, v = y / zs;
    P.u_c = std::min(std::max(u, cam.lim_x_lo), cam.lim_x_hi);
    P.v_c = std::min(std::max(v, cam.lim_y_lo), cam.lim_y_hi);
    // torch.clamp passes the gradient where lo <= u <= hi
    P.clamp_x = !(u >= cam.lim_x_lo && u <= cam.lim_x_hi);
    P.clamp_y = !(v >= cam.lim_y_lo && v <= cam.lim_y_hi);
    P.tx = P.u_c * zs;
    P.ty = P.v_c * zs;
    P.J[0] = cam.fx / zs;
    P.J[1] = 0;
    P.J[2] = -cam.fx * P.tx / (zs * zs);
    P.J[3] = 0;
    P.J[4] = cam.fy / zs;
    P.J[5] = -cam.fy * P.ty / (zs * zs);
    const F n = std::sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
    P.qnorm = std::max(n, F(1e-12));
    for (int i = 0; i < 4; ++i) P.q[i] = quat[i] / P.qnorm;
    const F w = P.q[0], qx = P.q[1], qy = P.q[2], qz = P.q[3];
    F* Q = P.Rq;
    Q[0] = 1 - 2 * (qy * qy + qz * qz); Q[1] = 2 * (qx * qy - w * qz);     Q[2] = 2 * (qx * qz + w * qy);
    Q[3] = 2 * (qx * qy + w * qz);     Q[4] = 1 - 2 * (qx * qx + qz * qz); Q[5] = 2 * (qy * qz - w * qx);
    Q[6] = 2 * (qx * qz - w * qy);     Q[7] = 2 * (qy * qz + w * qx);     Q[8] = 1 - 2 * (qx * qx + qy * qy);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) P.M[3 * i + j] = Q[3 * i + j] * s[j];
    // W = R M, C = W W^T
    F W[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) W[3 * i + j] = R[3 * i] * P.M[j] + R[3 * i + 1] * P.M[3 + j] + R[3 * i + 2] * P.M[6 + j];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) P.C[3 * i + j] = W[3 * i] * W[3 * j] + W[3 * i + 1] * W[3 * j + 1] + W[3 * i + 2] * W[3 * j + 2];
    // cov2d = J C J^T (J rows 0 and 1)
    F JC[6];
    for (int r = 0; r < 2; ++r)
        for (int j = 0; j < 3; ++j) JC[3 * r + j] = P.J[3 * r] * P.C[j] + P.J[3 * r + 1] * P.C[3 + j] + P.J[3 * r + 2] * P.C[6 + j];
    const F c00 = JC[0] * P.J[0] + JC[1] * P.J[1] + JC[2] * P.J[2];
    const F c01 = JC[0] * P.J[3] + JC[1] * P.J[4] + JC[2] * P.J[5];
    const F c11 = JC[3] * P.J[3] + JC[4] * P.J[4] + JC[5] * P.J[5];
    P.a = c00 + F(DILATION);
    P.b = c01;
    P.c = c11 + F(DILATION);
    const F det = P.a * P.c - P.b * P.b;
    P.valid = P.in_front && det > 0;
    P.det_s = P.valid ? det : F(1);
}

template <typename F>
void project_forward(const Camera<F>& cam, int64_t n, const F* means, const F* quats, const F* scales,
                     const F* opacities, int n_threads, F* means2d, F* conics, F* depths, int64_t* extents) {
    const int64_t chunk = 1024;
    parallel_for((n + chunk - 1) / chunk, n_threads, [&](int64_t k, int) {
        for (int64_t g = k * chunk; g < std::min(n, (k + 1) * chunk); ++g) {
            Projected<F> P;
            project_one(cam, means + 3 * g, quats + 4 * g, scales + 3 * g, P);
            conics[3 * g] = P.c / P.det_s;
            conics[3 * g + 1] = -P.b / P.det_s;
            conics[3 * g + 2] = P.a / P.det_s;
            const F mx = cam.fx * P.pc[0] / P.zs + cam.cx, my = cam.fy * P.pc[1] / P.zs + cam.cy;
            means2d[2 * g] = mx;
            means2d[2 * g + 1] = my;
            depths[g] = P.pc[2];
            F kk = F(3);
            if (opacities) kk = std::min(kk, F(std::sqrt(2 * std::log(std::max(F(255) * opacities[g], F(1))))));
            const F ex = std::ceil(kk * std::sqrt(std::max(P.a, F(0)))), ey = std::ceil(kk * std::sqrt(std::max(P.c, F(0))));
            const bool on_screen = mx + ex > 0 && mx - ex < cam.width && my + ey > 0 && my - ey < cam.height;
            const bool keep = P.valid && on_screen && std::isfinite(ex) && std::isfinite(ey) && kk > 0;
            extents[2 * g] = keep ? (int64_t)ex : 0;
            extents[2 * g + 1] = keep ? (int64_t)ey : 0;
        }
    });
}

template <typename F>
void project_backward(const Camera<F>& cam, int64_t n, const F* means, const F* quats, const F* scales,
                      const F* v_means2d, const F* v_conics, const F* v_depths, int n_threads,
                      F* v_means, F* v_quats, F* v_scales) {
    const int64_t chunk = 1024;
    const F* R = cam.R;
    parallel_for((n + chunk - 1) / chunk, n_threads, [&](int64_t k, int) {
        for (int64_t g = k * chunk; g < std::min(n, (k + 1) * chunk); ++g) {
            Projected<F> P;
            const F* s = scales + 3 * g;
            project_one(cam, means + 3 * g, quats + 4 * g, s, P);
            const F x = P.pc[0], y = P.pc[1], zs = P.zs, a = P.a, b = P.b, c = P.c, D = P.det_s;
            // conic = (c, -b, a) / D
            const F v0 = v_conics[3 * g], v1 = v_conics[3 * g + 1], v2 = v_conics[3 * g + 2];
            F ga, gb, gc;
            if (P.valid) {
                const F D2 = D * D;
                ga = -v0 * c * c / D2 + v1 * b * c / D2 + v2 * (1 / D - a * c / D2);
                gb = v0 * 2 * b * c / D2 + v1 * (-1 / D - 2 * b * b / D2) + v2 * 2 * a * b / D2;
                gc = v0 * (1 / D - c * a / D2) + v1 * b * a / D2 - v2 * a * a / D2;
            } else {
                ga = v2;
                gb = -v1;
                gc = v0;
            }
            // dL/dcov2d as a symmetric 2x2: [[ga, gb/2], [gb/2, gc]]
            const F G[4] = {ga, gb / 2, gb / 2, gc};
            // dL/dJ = 2 G J C (2x3); dL/dC = J^T G J (3x3)
            F JC[6];
            for (int r = 0; r < 2; ++r)
                for (int j = 0; j < 3; ++j) JC[3 * r + j] = P.J[3 * r] * P.C[j] + P.J[3 * r + 1] * P.C[3 + j] + P.J[3 * r + 2] * P.C[6 + j];
            F gJ[6];
            for (int r = 0; r < 2; ++r)
                for (int j = 0; j < 3; ++j) gJ[3 * r + j] = 2 * (G[2 * r] * JC[j] + G[2 * r + 1] * JC[3 + j]);
            F GJ[6];  // G J (2x3)
            for (int r = 0; r < 2; ++r)
                for (int j = 0; j < 3; ++j) GJ[3 * r + j] = G[2 * r] * P.J[j] + G[2 * r + 1] * P.J[3 + j];
            F gC[9];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) gC[3 * i + j] = P.J[i] * GJ[j] + P.J[3 + i] * GJ[3 + j];
            // C = R S R^T: dL/dS = R^T gC R; S = M M^T: dL/dM = 2 dL/dS M (dL/dS symmetric)
            F T1[9], gS[9];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) T1[3 * i + j] = gC[3 * i] * R[j] + gC[3 * i + 1] * R[3 + j] + gC[3 * i + 2] * R[6 + j];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) gS[3 * i + j] = R[i] * T1[j] + R[3 + i] * T1[3 + j] + R[6 + i] * T1[6 + j];
            F gM[9];
            for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j)
                    gM[3 * i + j] = (gS[3 * i] + gS[i]) * P.M[j] + (gS[3 * i + 1] + gS[3 + i]) * P.M[3 + j] + (gS[3 * i + 2] + gS[6 + i]) * P.M[6 + j];
            F gQ[9];
            for (int j = 0; j < 3; ++j) {
                v_scales[3 * g + j] = gM[j] * P.Rq[j] + gM[3 + j] * P.Rq[3 + j] + gM[6 + j] * P.Rq[6 + j];
                for (int i = 0; i < 3; ++i) gQ[3 * i + j] = gM[3 * i + j] * s[j];
            }
            const F w = P.q[0], qx = P.q[1], qy = P.q[2], qz = P.q[3];
            F gq[4];
            gq[0] = 2 * (-qz * gQ[1] + qy * gQ[2] + qz * gQ[3] - qx * gQ[5] - qy * gQ[6] + qx * gQ[7]);
            gq[1] = 2 * (qy * gQ[1] + qz * gQ[2] + qy * gQ[3] - 2 * qx * gQ[4] - w * gQ[5] + qz * gQ[6] + w * gQ[7] - 2 * qx * gQ[8]);
            gq[2] = 2 * (-2 * qy * gQ[0] + qx * gQ[1] + w * gQ[2] + qx * gQ[3] + qz * gQ[5] - w * gQ[6] + qz * gQ[7] - 2 * qy * gQ[8]);
            gq[3] = 2 * (-2 * qz * gQ[0] - w * gQ[1] + qx * gQ[2] + w * gQ[3] - 2 * qz * gQ[4] + qy * gQ[5] + qx * gQ[6] + qy * gQ[7]);
            // q = quat / max(|quat|, 1e-12)
            const F dot = gq[0] * w + gq[1] * qx + gq[2] * qy + gq[3] * qz;
            const bool normed = P.qnorm > F(1e-12);
            for (int i = 0; i < 4; ++i) v_quats[4 * g + i] = (gq[i] - (normed ? P.q[i] * dot : F(0))) / P.qnorm;
            // J = [[fx/zs, 0, -fx tx/zs^2], [0, fy/zs, -fy ty/zs^2]]
            const F fx = cam.fx, fy = cam.fy, zs2 = zs * zs, zs3 = zs2 * zs;
            F g_zs = -gJ[0] * fx / zs2 + gJ[2] * 2 * fx * P.tx / zs3 - gJ[4] * fy / zs2 + gJ[5] * 2 * fy * P.ty / zs3;
            const F g_tx = -gJ[2] * fx / zs2, g_ty = -gJ[5] * fy / zs2;
            F g_x = 0, g_y = 0;
            // tx = clamp(x / zs) zs: inside the clamp d tx = dx (the zs terms cancel)
            if (P.clamp_x) g_zs += g_tx * P.u_c; else { g_x += g_tx; g_zs += g_tx * (P.u_c - x / zs); }
            if (P.clamp_y) g_zs += g_ty * P.v_c; else { g_y += g_ty; g_zs += g_ty * (P.v_c - y / zs); }
            // means2d = (fx x / zs + cx, fy y / zs + cy)
            const F vm0 = v_means2d[2 * g], vm1 = v_means2d[2 * g + 1];
            g_x += vm0 * fx / zs;
            g_y += vm1 * fy / zs;
            g_zs += -vm0 * fx * x / zs2 - vm1 * fy * y / zs2;
            F g_z = (v_depths ? v_depths[g] : F(0)) + (P.in_front ? g_zs : F(0));
            // pc = R m + t
            for (int j = 0; j < 3; ++j) v_means[3 * g + j] = R[j] * g_x + R[3 + j] * g_y + R[6 + j] * g_z;
        }
    });
}

}  // namespace

#define IBR_EXPORT_PROJECTION(F, SUFFIX)                                                          \
    extern "C" void ibr_project_forward_##SUFFIX(                                                 \
        const F* viewmat, const F* K, int64_t width, int64_t height, double near, int64_t n,      \
        const F* means, const F* quats, const F* scales, const F* opacities, int n_threads,       \
        F* means2d, F* conics, F* depths, int64_t* extents) {                                     \
        project_forward(make_camera<F>(viewmat, K, width, height, F(near)), n, means, quats,      \
                        scales, opacities, n_threads, means2d, conics, depths, extents);          \
    }                                                                                             \
    extern "C" void ibr_project_backward_##SUFFIX(                                                \
        const F* viewmat, const F* K, int64_t width, int64_t height, double near, int64_t n,      \
        const F* means, const F* quats, const F* scales, const F* v_means2d, const F* v_conics,   \
        const F* v_depths, int n_threads, F* v_means, F* v_quats, F* v_scales) {                  \
        project_backward(make_camera<F>(viewmat, K, width, height, F(near)), n, means, quats,     \
                         scales, v_means2d, v_conics, v_depths, n_threads, v_means, v_quats,      \
                         v_scales);                                                               \
    }

IBR_EXPORT_PROJECTION(float, f32)
IBR_EXPORT_PROJECTION(double, f64)
