// Batched geometric Jacobian of a revolute chain in the base frame, as an XLA FFI
// CPU handler (target "stiffbayes_jacobian_base", registered by _native.py).
//
// The same formulas as the pure-JAX core in kinematics.py (_chain_t and
// _jacobian_rows_t), in the same order (they agree to a few ulp), on blocks of NB configurations laid out
// as structure-of-arrays so that the compiler vectorises over the configurations:
//
//   G_i = G_{i-1} (a_i ⊗ (cos θ_i/2 + k sin θ_i/2)),  p_i = p_{i-1} + R(G_{i-1}) t_i,
//   z_i = R(G_i) e_z,  J_i = [z_i × (p_tcp - p_i); z_i]   (seed 000 eq. 49-50),
//
// with θ_i = q_i + o_i, the constant quaternions a_i, a_i ⊗ k and translations t_i
// from kinematics._chain_constants (row n is the tool, angle 0), and sin/cos by the
// Cody-Waite reduction and fdlibm kernels of kinematics._sincos. No FMA contraction
// (-ffp-contract=off), so results do not depend on the instruction set chosen at run
// time. It is only the forward pass: derivatives go through the pure-JAX core.
//
// As a Python extension module it has one function, jacobian_base_handler(), which
// returns the handler as a PyCapsule for jax.ffi.register_ffi_target.
//
// Inputs (float64, row-major): q (..., n), offsets (n), a (n+1, 4), a_rz (n+1, 4),
// t (n+1, 3). Output: J (..., 6, n), rows [v; ω].

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kBlock = 64;     // configurations per block
constexpr int kMaxJoints = 16;  // kinematics.py uses the JAX core above this

constexpr double kPio2_1 = 1.570796251296997, kPio2_2 = 7.549789415861596e-08,
                 kPio2_3 = 5.390302529957765e-15, kPio2_4 = 3.2820035428735005e-22;
constexpr double kTwoOverPi = 0.6366197723675814;
constexpr double kRound = 6755399441055744.0;  // 1.5 * 2^52: (x + kRound) - kRound = rint(x)
constexpr double S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
                 S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
                 S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
constexpr double C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
                 C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
                 C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;

inline void SinCos(const double* x, double* s, double* c, int m) {
  for (int j = 0; j < m; ++j) {
    double k = x[j] * kTwoOverPi;
    k = (k + kRound) - kRound;  // round half to even, as jnp.round (|k| < 2^51)
    double r = x[j] - k * kPio2_1;
    r = r - k * kPio2_2;
    r = r - k * kPio2_3;
    r = r - k * kPio2_4;
    double z = r * r;
    double sr = r + r * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
    double cr = 1.0 - 0.5 * z + z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));
    int quadrant = static_cast<int>(k) & 3;  // two's complement: k mod 4 for negative k too
    double ss = (quadrant & 1) ? cr : sr;
    double cc = (quadrant & 1) ? sr : cr;
    s[j] = (quadrant & 2) ? -ss : ss;
    c[j] = ((quadrant + 1) & 2) ? -cc : cc;
  }
}

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#endif
void JacobianBaseKernel(int64_t batch, int64_t n, const double* q, const double* offsets,
                        const double* a, const double* a_rz, const double* t, double* out) {
  alignas(64) double half[kBlock], sh[kMaxJoints][kBlock], ch[kMaxJoints][kBlock];
  alignas(64) double z_rows[kMaxJoints][3][kBlock], p_rows[kMaxJoints][3][kBlock];
  alignas(64) double qw[kBlock], qx[kBlock], qy[kBlock], qz[kBlock];
  alignas(64) double px[kBlock], py[kBlock], pz[kBlock];
  for (int64_t b0 = 0; b0 < batch; b0 += kBlock) {
    const int m = (batch - b0) < kBlock ? static_cast<int>(batch - b0) : kBlock;
    for (int64_t i = 0; i < n; ++i) {
      for (int j = 0; j < m; ++j) half[j] = (q[(b0 + j) * n + i] + offsets[i]) * 0.5;
      SinCos(half, sh[i], ch[i], m);
    }
    for (int j = 0; j < m; ++j) {
      qw[j] = 1.0; qx[j] = 0.0; qy[j] = 0.0; qz[j] = 0.0;
      px[j] = 0.0; py[j] = 0.0; pz[j] = 0.0;
    }
    for (int64_t i = 0; i <= n; ++i) {
      const double* A = a + 4 * i;
      const double* R = a_rz + 4 * i;
      const double* T = t + 3 * i;
      const double a0 = A[0], a1 = A[1], a2 = A[2], a3 = A[3];
      const double r0 = R[0], r1 = R[1], r2 = R[2], r3 = R[3];
      const double t0 = T[0], t1 = T[1], t2 = T[2];
      // p <- p + R(quat) t   (kinematics._qrot)
      for (int j = 0; j < m; ++j) {
        const double w = qw[j], x = qx[j], y = qy[j], z = qz[j];
        const double cx = y * t2 - z * t1, cy = z * t0 - x * t2, cz = x * t1 - y * t0;
        px[j] = px[j] + (t0 + 2.0 * (w * cx + y * cz - z * cy));
        py[j] = py[j] + (t1 + 2.0 * (w * cy + z * cx - x * cz));
        pz[j] = pz[j] + (t2 + 2.0 * (w * cz + x * cy - y * cx));
      }
      if (i == n) break;  // the tool step: only its translation matters for J
      const double* c = ch[i];
      const double* s = sh[i];
      // quat <- (quat ⊗ a) cos + (quat ⊗ a_rz) sin   (kinematics._qmul_const)
      for (int j = 0; j < m; ++j) {
        const double w = qw[j], x = qx[j], y = qy[j], z = qz[j];
        const double u0 = w * a0 - x * a1 - y * a2 - z * a3;
        const double u1 = w * a1 + x * a0 + y * a3 - z * a2;
        const double u2 = w * a2 - x * a3 + y * a0 + z * a1;
        const double u3 = w * a3 + x * a2 - y * a1 + z * a0;
        const double v0 = w * r0 - x * r1 - y * r2 - z * r3;
        const double v1 = w * r1 + x * r0 + y * r3 - z * r2;
        const double v2 = w * r2 - x * r3 + y * r0 + z * r1;
        const double v3 = w * r3 + x * r2 - y * r1 + z * r0;
        const double nw = u0 * c[j] + v0 * s[j], nx = u1 * c[j] + v1 * s[j];
        const double ny = u2 * c[j] + v2 * s[j], nz = u3 * c[j] + v3 * s[j];
        qw[j] = nw; qx[j] = nx; qy[j] = ny; qz[j] = nz;
        z_rows[i][0][j] = 2.0 * (nx * nz + nw * ny);  // kinematics._qaxis
        z_rows[i][1][j] = 2.0 * (ny * nz - nw * nx);
        z_rows[i][2][j] = 1.0 - 2.0 * (nx * nx + ny * ny);
        p_rows[i][0][j] = px[j];
        p_rows[i][1][j] = py[j];
        p_rows[i][2][j] = pz[j];
      }
    }
    // px, py, pz now hold the TCP position; write J (..., 6, n) configuration by configuration
    for (int j = 0; j < m; ++j) {
      double* o = out + (b0 + j) * 6 * n;
      for (int64_t i = 0; i < n; ++i) {
        const double z0 = z_rows[i][0][j], z1 = z_rows[i][1][j], z2 = z_rows[i][2][j];
        const double d0 = px[j] - p_rows[i][0][j], d1 = py[j] - p_rows[i][1][j],
                     d2 = pz[j] - p_rows[i][2][j];
        o[i] = z1 * d2 - z2 * d1;
        o[n + i] = z2 * d0 - z0 * d2;
        o[2 * n + i] = z0 * d1 - z1 * d0;
        o[3 * n + i] = z0;
        o[4 * n + i] = z1;
        o[5 * n + i] = z2;
      }
    }
  }
}

ffi::Error JacobianBase(ffi::Buffer<ffi::F64> q, ffi::Buffer<ffi::F64> offsets,
                        ffi::Buffer<ffi::F64> a, ffi::Buffer<ffi::F64> a_rz,
                        ffi::Buffer<ffi::F64> t, ffi::ResultBuffer<ffi::F64> out) {
  auto dims = q.dimensions();
  if (dims.size() == 0) return ffi::Error::InvalidArgument("stiffbayes_jacobian_base: q is a scalar");
  const int64_t n = dims.back();
  if (n < 1 || n > kMaxJoints)
    return ffi::Error::InvalidArgument("stiffbayes_jacobian_base: 1..16 joints supported");
  if (offsets.element_count() != static_cast<size_t>(n) ||
      a.element_count() != static_cast<size_t>(4 * (n + 1)) ||
      a_rz.element_count() != static_cast<size_t>(4 * (n + 1)) ||
      t.element_count() != static_cast<size_t>(3 * (n + 1)))
    return ffi::Error::InvalidArgument("stiffbayes_jacobian_base: chain constants do not match q");
  const int64_t batch = static_cast<int64_t>(q.element_count()) / n;
  if (out->element_count() != static_cast<size_t>(batch * 6 * n))
    return ffi::Error::InvalidArgument("stiffbayes_jacobian_base: output size");
  JacobianBaseKernel(batch, n, q.typed_data(), offsets.typed_data(), a.typed_data(),
                     a_rz.typed_data(), t.typed_data(), out->typed_data());
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(StiffbayesJacobianBase, JacobianBase,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // q
                                  .Arg<ffi::Buffer<ffi::F64>>()  // offsets
                                  .Arg<ffi::Buffer<ffi::F64>>()  // a
                                  .Arg<ffi::Buffer<ffi::F64>>()  // a_rz
                                  .Arg<ffi::Buffer<ffi::F64>>()  // t
                                  .Ret<ffi::Buffer<ffi::F64>>());  // J

// ---------------------------------------------------------------- Python module
namespace {

PyObject* JacobianBaseHandler(PyObject*, PyObject*) {
  return PyCapsule_New(reinterpret_cast<void*>(&StiffbayesJacobianBase), nullptr, nullptr);
}

PyMethodDef kMethods[] = {
    {"jacobian_base_handler", JacobianBaseHandler, METH_NOARGS,
     "The XLA FFI handler of the batched base-frame Jacobian, as a PyCapsule."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_kinematics_cpu",
                       "Compiled CPU kernel of stiffbayes.jacobian_base (XLA FFI).", -1, kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__kinematics_cpu(void) { return PyModule_Create(&kModule); }
