// Native CPU EWA projection of 3D Gaussians (forward and hand-written backward).
//
// Same math as stdloc/render/projection.py (the reference, differentiated by autograd):
//   t = Rv mu + tv, culled unless near < t.z < far;
//   Sigma = Rg diag(s)^2 Rg^T, Sigma_c = Rv Sigma Rv^T;
//   J at the mean clamped to 1.3x the field of view (gsplat), Sigma_2d = J Sigma_c J^T + eps2d I;
//   conic = Sigma_2d^-1 as (a, b, c); radius = ceil(3 sqrt(lambda_max)); 3DGS tile rectangle.
// Gradients flow to means, quats (unnormalised) and scales; the pose is a constant.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <utility>
#include <vector>

namespace {

struct Cam {
  double R[9], t[3], fx, fy, cx, cy, lxp, lxn, lyp, lyn, near, far, eps2d;
  int64_t width, height, tile, tiles_x, tiles_y;
};

Cam make_cam(const torch::Tensor& viewmat, const torch::Tensor& K, int64_t width,
             int64_t height, double near, double far, double eps2d, int64_t tile) {
  auto v = viewmat.to(torch::kDouble).contiguous();
  auto k = K.to(torch::kDouble).contiguous();
  const double* vp = v.data_ptr<double>();
  const double* kp = k.data_ptr<double>();
  Cam c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = vp[4 * i + j];
    c.t[i] = vp[4 * i + 3];
  }
  c.fx = kp[0];
  c.fy = kp[4];
  c.cx = kp[2];
  c.cy = kp[5];
  const double tan_x = 0.5 * width / c.fx, tan_y = 0.5 * height / c.fy;
  c.lxp = (width - c.cx) / c.fx + 0.3 * tan_x;
  c.lxn = c.cx / c.fx + 0.3 * tan_x;
  c.lyp = (height - c.cy) / c.fy + 0.3 * tan_y;
  c.lyn = c.cy / c.fy + 0.3 * tan_y;
  c.near = near;
  c.far = far;
  c.eps2d = eps2d;
  c.width = width;
  c.height = height;
  c.tile = tile;
  c.tiles_x = (width + tile - 1) / tile;
  c.tiles_y = (height + tile - 1) / tile;
  return c;
}

// Rotation matrix (row-major) of the normalised quaternion q = (w, x, y, z).
void quat_to_rot(const double q[4], double R[9]) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
}

// C = A B for 3x3 row-major; At / Bt select transposes.
void mat3(const double* A, bool At, const double* B, bool Bt, double* C) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double s = 0;
      for (int k = 0; k < 3; ++k) s += (At ? A[3 * k + i] : A[3 * i + k]) * (Bt ? B[3 * j + k] : B[3 * k + j]);
      C[3 * i + j] = s;
    }
}

// Everything the forward computes for one Gaussian, reused by the backward.
struct Fwd {
  bool ok;
  double qn[4], qnorm, Rg[9], M[9], Sc[9], tcam[3], tx, ty, clamp_x, clamp_y, J[6], a, b, c, det;
};

template <typename scalar_t>
Fwd forward_one(const scalar_t* mu, const scalar_t* q, const scalar_t* s, const Cam& cam) {
  Fwd f;
  for (int i = 0; i < 3; ++i)
    f.tcam[i] = cam.R[3 * i] * mu[0] + cam.R[3 * i + 1] * mu[1] + cam.R[3 * i + 2] * mu[2] + cam.t[i];
  const double z = f.tcam[2];
  f.ok = z > cam.near && z < cam.far;
  const double zs = f.ok ? z : 1.0;
  f.qnorm = std::sqrt(double(q[0]) * q[0] + double(q[1]) * q[1] + double(q[2]) * q[2] + double(q[3]) * q[3]);
  for (int i = 0; i < 4; ++i) f.qn[i] = q[i] / f.qnorm;
  quat_to_rot(f.qn, f.Rg);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) f.M[3 * i + j] = f.Rg[3 * i + j] * s[j];
  double S[9], T[9];
  mat3(f.M, false, f.M, true, S);     // Sigma = M M^T
  mat3(cam.R, false, S, false, T);    // Rv Sigma
  mat3(T, false, cam.R, true, f.Sc);  // Rv Sigma Rv^T
  const double ux = f.tcam[0] / zs, uy = f.tcam[1] / zs;
  const double cux = std::min(std::max(ux, -cam.lxn), cam.lxp);
  const double cuy = std::min(std::max(uy, -cam.lyn), cam.lyp);
  f.clamp_x = (ux >= -cam.lxn && ux <= cam.lxp) ? 0.0 : 1.0;
  f.clamp_y = (uy >= -cam.lyn && uy <= cam.lyp) ? 0.0 : 1.0;
  f.tx = zs * cux;
  f.ty = zs * cuy;
  f.J[0] = cam.fx / zs; f.J[1] = 0; f.J[2] = -cam.fx * f.tx / (zs * zs);
  f.J[3] = 0; f.J[4] = cam.fy / zs; f.J[5] = -cam.fy * f.ty / (zs * zs);
  // Sigma_2d = J Sc J^T (2x2)
  double JS[6];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j)
      JS[3 * i + j] = f.J[3 * i] * f.Sc[j] + f.J[3 * i + 1] * f.Sc[3 + j] + f.J[3 * i + 2] * f.Sc[6 + j];
  auto row_dot = [&](int i, int k) {
    return JS[3 * i] * f.J[3 * k] + JS[3 * i + 1] * f.J[3 * k + 1] + JS[3 * i + 2] * f.J[3 * k + 2];
  };
  f.a = row_dot(0, 0) + cam.eps2d;
  f.b = row_dot(0, 1);
  f.c = row_dot(1, 1) + cam.eps2d;
  f.det = f.a * f.c - f.b * f.b;
  f.ok = f.ok && f.det > 0;
  return f;
}

std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats,
                                           torch::Tensor scales, torch::Tensor viewmat,
                                           torch::Tensor K, int64_t width, int64_t height,
                                           double near, double far, double eps2d, int64_t tile) {
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must be [N, 3]");
  const int64_t n = means.size(0);
  TORCH_CHECK(quats.sizes() == torch::IntArrayRef({n, 4}), "quats must be [N, 4]");
  TORCH_CHECK(scales.sizes() == torch::IntArrayRef({n, 3}), "scales must be [N, 3]");
  means = means.contiguous(); quats = quats.contiguous(); scales = scales.contiguous();
  const Cam cam = make_cam(viewmat, K, width, height, near, far, eps2d, tile);
  auto opts = means.options();
  auto means2d = torch::zeros({n, 2}, opts);
  auto conics = torch::zeros({n, 3}, opts);
  auto depths = torch::empty({n}, opts);
  auto radii = torch::zeros({n}, opts.dtype(torch::kInt));
  auto rects = torch::zeros({n, 4}, opts.dtype(torch::kInt));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* q = quats.data_ptr<scalar_t>();
    const scalar_t* s = scales.data_ptr<scalar_t>();
    scalar_t* m2 = means2d.data_ptr<scalar_t>();
    scalar_t* con = conics.data_ptr<scalar_t>();
    scalar_t* dep = depths.data_ptr<scalar_t>();
    int32_t* rad = radii.data_ptr<int32_t>();
    int32_t* rec = rects.data_ptr<int32_t>();
    at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t* m = mu + 3 * i;
        const double z = cam.R[6] * m[0] + cam.R[7] * m[1] + cam.R[8] * m[2] + cam.t[2];
        if (!(z > cam.near && z < cam.far)) {
          // culled by depth (often half a room's map): its radius and rectangle stay 0 and
          // nothing reads its conic, so the covariance is not computed
          dep[i] = scalar_t(z);
          for (int k = 0; k < 2; ++k)
            m2[2 * i + k] = scalar_t((k ? cam.fy : cam.fx) *
                                         (cam.R[3 * k] * m[0] + cam.R[3 * k + 1] * m[1] +
                                          cam.R[3 * k + 2] * m[2] + cam.t[k]) +
                                     (k ? cam.cy : cam.cx));
          continue;
        }
        const Fwd f = forward_one(m, q + 4 * i, s + 3 * i, cam);
        dep[i] = scalar_t(f.tcam[2]);
        const double zs = (f.tcam[2] > cam.near && f.tcam[2] < cam.far) ? f.tcam[2] : 1.0;
        const double u = cam.fx * f.tcam[0] / zs + cam.cx, v = cam.fy * f.tcam[1] / zs + cam.cy;
        m2[2 * i] = scalar_t(u);
        m2[2 * i + 1] = scalar_t(v);
        const double dets = f.ok ? f.det : 1.0;
        con[3 * i] = scalar_t(f.c / dets);
        con[3 * i + 1] = scalar_t(-f.b / dets);
        con[3 * i + 2] = scalar_t(f.a / dets);
        if (!f.ok) continue;
        const double mid = 0.5 * (f.a + f.c);
        const double lam = mid + std::sqrt(std::max(mid * mid - f.det, 0.1));
        const double r = std::ceil(3.0 * std::sqrt(lam));
        if (!std::isfinite(r) || !std::isfinite(u) || !std::isfinite(v)) continue;
        rad[i] = int32_t(r);
        const double ts = double(cam.tile);
        auto clip = [](double x, int64_t hi) { return int32_t(std::min(std::max(std::trunc(x), 0.0), double(hi))); };
        const double uu = std::min(std::max(u, -1e9), 1e9), vv = std::min(std::max(v, -1e9), 1e9);
        rec[4 * i] = clip((uu - r) / ts, cam.tiles_x);
        rec[4 * i + 1] = clip((vv - r) / ts, cam.tiles_y);
        rec[4 * i + 2] = clip((uu + r + ts - 1) / ts, cam.tiles_x);
        rec[4 * i + 3] = clip((vv + r + ts - 1) / ts, cam.tiles_y);
      }
    });
  });
  return {means2d, conics, depths, radii, rects};
}

std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats,
                                            torch::Tensor scales, torch::Tensor viewmat,
                                            torch::Tensor K, int64_t width, int64_t height,
                                            double near, double far, double eps2d,
                                            int64_t tile, torch::Tensor g_means2d,
                                            torch::Tensor g_conics, torch::Tensor g_depths) {
  const int64_t n = means.size(0);
  means = means.contiguous(); quats = quats.contiguous(); scales = scales.contiguous();
  g_means2d = g_means2d.contiguous(); g_conics = g_conics.contiguous(); g_depths = g_depths.contiguous();
  const Cam cam = make_cam(viewmat, K, width, height, near, far, eps2d, tile);
  auto g_means = torch::zeros_like(means);
  auto g_quats = torch::zeros_like(quats);
  auto g_scales = torch::zeros_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    const scalar_t* mu = means.data_ptr<scalar_t>();
    const scalar_t* q = quats.data_ptr<scalar_t>();
    const scalar_t* s = scales.data_ptr<scalar_t>();
    const scalar_t* gm2 = g_means2d.data_ptr<scalar_t>();
    const scalar_t* gco = g_conics.data_ptr<scalar_t>();
    const scalar_t* gde = g_depths.data_ptr<scalar_t>();
    scalar_t* gmu = g_means.data_ptr<scalar_t>();
    scalar_t* gq = g_quats.data_ptr<scalar_t>();
    scalar_t* gs = g_scales.data_ptr<scalar_t>();
    at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        // every gradient is linear in these: a Gaussian that got none (not visible, most of
        // a map in a given view) keeps zeros without recomputing its projection
        if (gm2[2 * i] == 0 && gm2[2 * i + 1] == 0 && gco[3 * i] == 0 && gco[3 * i + 1] == 0 &&
            gco[3 * i + 2] == 0 && gde[i] == 0)
          continue;
        const Fwd f = forward_one(mu + 3 * i, q + 4 * i, s + 3 * i, cam);
        const bool in_depth = f.tcam[2] > cam.near && f.tcam[2] < cam.far;
        double gt[3] = {0, 0, double(gde[i])};  // d depth / d t = e_z (always)
        if (in_depth) {
          const double z = f.tcam[2];
          // means2d
          gt[0] += gm2[2 * i] * cam.fx / z;
          gt[1] += gm2[2 * i + 1] * cam.fy / z;
          gt[2] += -(gm2[2 * i] * cam.fx * f.tcam[0] + gm2[2 * i + 1] * cam.fy * f.tcam[1]) / (z * z);
        }
        if (f.ok) {
          const double z = f.tcam[2];
          // conic (A, B, C) = (c, -b, a) / det  ->  (a, b, c)
          const double gA = gco[3 * i], gB = gco[3 * i + 1], gC = gco[3 * i + 2];
          const double a = f.a, b = f.b, c = f.c, d2 = f.det * f.det;
          const double ga = (-gA * c * c + gB * b * c - gC * b * b) / d2;
          const double gb = (2 * gA * b * c - gB * (f.det + 2 * b * b) + 2 * gC * a * b) / d2;
          const double gc = (-gA * b * b + gB * a * b - gC * a * a) / d2;
          const double G2[4] = {ga, 0.5 * gb, 0.5 * gb, gc};  // symmetric 2x2
          // dL/dSc = J^T G2 J ; dL/dJ = 2 G2 J Sc
          double G2J[6];
          for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k) G2J[3 * r + k] = G2[2 * r] * f.J[k] + G2[2 * r + 1] * f.J[3 + k];
          double gSc[9];
          for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k) gSc[3 * r + k] = f.J[r] * G2J[k] + f.J[3 + r] * G2J[3 + k];
          double gJ[6];
          for (int r = 0; r < 2; ++r)
            for (int k = 0; k < 3; ++k)
              gJ[3 * r + k] = 2 * (G2J[3 * r] * f.Sc[k] + G2J[3 * r + 1] * f.Sc[3 + k] + G2J[3 * r + 2] * f.Sc[6 + k]);
          // J -> z, tx, ty
          const double z2 = z * z, z3 = z2 * z;
          const double gtx = gJ[2] * (-cam.fx / z2), gty = gJ[5] * (-cam.fy / z2);
          gt[2] += gJ[0] * (-cam.fx / z2) + gJ[2] * (2 * cam.fx * f.tx / z3) + gJ[4] * (-cam.fy / z2) +
                   gJ[5] * (2 * cam.fy * f.ty / z3);
          // tx = t.x unclamped, z * limit when clamped
          if (f.clamp_x == 0) gt[0] += gtx; else gt[2] += gtx * f.tx / z;
          if (f.clamp_y == 0) gt[1] += gty; else gt[2] += gty * f.ty / z;
          // Sc = Rv S Rv^T -> gS = Rv^T gSc Rv ; S = M M^T -> gM = 2 gS M
          double T[9], gS[9], gM[9];
          mat3(cam.R, true, gSc, false, T);
          mat3(T, false, cam.R, false, gS);
          mat3(gS, false, f.M, false, gM);
          for (double& v : gM) v *= 2;
          // M = Rg diag(s)
          double gR[9];
          for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k) {
              gs[3 * i + k] += scalar_t(gM[3 * r + k] * f.Rg[3 * r + k]);
              gR[3 * r + k] = gM[3 * r + k] * s[3 * i + k];
            }
          const double w = f.qn[0], x = f.qn[1], y = f.qn[2], zq = f.qn[3];
          const double dw = 2 * (-zq * gR[1] + y * gR[2] + zq * gR[3] - x * gR[5] - y * gR[6] + x * gR[7]);
          const double dx = 2 * (y * gR[1] + zq * gR[2] + y * gR[3] - 2 * x * gR[4] - w * gR[5] +
                                 zq * gR[6] + w * gR[7] - 2 * x * gR[8]);
          const double dy = 2 * (-2 * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + zq * gR[5] -
                                 w * gR[6] + zq * gR[7] - 2 * y * gR[8]);
          const double dz = 2 * (-2 * zq * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] - 2 * zq * gR[4] +
                                 y * gR[5] + x * gR[6] + y * gR[7]);
          const double gqn[4] = {dw, dx, dy, dz};
          const double proj = gqn[0] * f.qn[0] + gqn[1] * f.qn[1] + gqn[2] * f.qn[2] + gqn[3] * f.qn[3];
          for (int k = 0; k < 4; ++k) gq[4 * i + k] = scalar_t((gqn[k] - f.qn[k] * proj) / f.qnorm);
        }
        // t = Rv mu + tv -> g_mu = Rv^T g_t
        for (int k = 0; k < 3; ++k)
          gmu[3 * i + k] = scalar_t(cam.R[k] * gt[0] + cam.R[3 + k] * gt[1] + cam.R[6 + k] * gt[2]);
      }
    });
  });
  return {g_means, g_quats, g_scales};
}

// Per-tile lists of the visible Gaussians, front to back: the native twin of
// stdloc.render.projection.bin_tiles with the same output. A Gaussian is visible when its
// radius is positive and its tile rectangle is not empty. One sort of the visible Gaussians
// by (depth, index), then a counting sort by tile, which keeps that order inside each tile.
template <typename scalar_t>
std::vector<torch::Tensor> bin_tiles_impl(const torch::Tensor& rects, const torch::Tensor& depths,
                                          const torch::Tensor& radii, int64_t tiles_x,
                                          int64_t tiles_y) {
  const int64_t n = rects.size(0), n_tiles = tiles_x * tiles_y;
  const int32_t* rec = rects.data_ptr<int32_t>();
  const int32_t* rad = radii.data_ptr<int32_t>();
  const scalar_t* dep = depths.data_ptr<scalar_t>();
  std::vector<std::pair<scalar_t, int64_t>> order;
  order.reserve(size_t(n));
  for (int64_t i = 0; i < n; ++i) {
    const int32_t* r = rec + 4 * i;
    if (rad[i] > 0 && r[2] > r[0] && r[3] > r[1]) order.emplace_back(dep[i], i);
  }
  std::sort(order.begin(), order.end());  // by depth, ties by index: a stable argsort
  auto ranges = torch::zeros({n_tiles + 1}, torch::dtype(torch::kLong));
  int64_t* rg = ranges.data_ptr<int64_t>();
  for (const auto& o : order) {
    const int32_t* r = rec + 4 * o.second;
    for (int32_t ty = r[1]; ty < r[3]; ++ty)
      for (int32_t tx = r[0]; tx < r[2]; ++tx) ++rg[ty * tiles_x + tx + 1];
  }
  for (int64_t t = 0; t < n_tiles; ++t) rg[t + 1] += rg[t];
  auto gaussians = torch::empty({rg[n_tiles]}, torch::dtype(torch::kLong));
  int64_t* out = gaussians.data_ptr<int64_t>();
  std::vector<int64_t> cursor(rg, rg + n_tiles);
  for (const auto& o : order) {
    const int32_t* r = rec + 4 * o.second;
    for (int32_t ty = r[1]; ty < r[3]; ++ty)
      for (int32_t tx = r[0]; tx < r[2]; ++tx) out[cursor[ty * tiles_x + tx]++] = o.second;
  }
  return {ranges, gaussians};
}

std::vector<torch::Tensor> bin_tiles(torch::Tensor rects, torch::Tensor depths,
                                     torch::Tensor radii, int64_t tiles_x, int64_t tiles_y) {
  const int64_t n = rects.size(0);
  TORCH_CHECK(rects.dim() == 2 && rects.size(1) == 4 && rects.scalar_type() == torch::kInt,
              "rects must be [N, 4] int32");
  TORCH_CHECK(depths.dim() == 1 && depths.size(0) == n, "depths must be [N]");
  TORCH_CHECK(radii.dim() == 1 && radii.size(0) == n && radii.scalar_type() == torch::kInt,
              "radii must be [N] int32");
  rects = rects.contiguous(); depths = depths.contiguous(); radii = radii.contiguous();
  std::vector<torch::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(depths.scalar_type(), "bin_tiles", [&] {
    out = bin_tiles_impl<scalar_t>(rects, depths, radii, tiles_x, tiles_y);
  });
  return out;
}

}  // namespace

void register_projection(pybind11::module& m) {
  m.def("bin_tiles", &bin_tiles, "per-tile front-to-back Gaussian lists (CPU)");
  m.def("project_forward", &project_forward, "EWA projection forward (CPU)");
  m.def("project_backward", &project_backward, "EWA projection backward (CPU)");
}
