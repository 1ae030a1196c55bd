// float32 matrix product for XLA:CPU through OpenBLAS (scipy-openblas32), as an XLA FFI handler.
//
//   out[*batch, M, N] = op(a)[*batch, M, K] @ op(b)[*batch, K, N],   op(x) = x or x^T (last two dims)
//
// a and b have the same rank r >= 2; the leading r - 2 dims are batch dims that broadcast (each is
// either equal or 1 in one operand), which is what vmap_method="expand_dims" hands over. When b has
// no batch (all ones) and a is not transposed, every batch of a is folded into the rows of one GEMM.
// Built and loaded by rae_nwm_jax/kernels/blas.py; see that file for the contract.

#include <cstdint>
#include <string>
#include <vector>

#include "cblas.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kMaxBlasInt = 2147483647;

ffi::Error Gemm(ffi::Buffer<ffi::F32> a, ffi::Buffer<ffi::F32> b, ffi::ResultBuffer<ffi::F32> out,
                bool trans_a, bool trans_b) {
  auto da = a.dimensions(), db = b.dimensions(), dout = out->dimensions();
  const int64_t rank = static_cast<int64_t>(da.size());
  if (rank < 2 || static_cast<int64_t>(db.size()) != rank || static_cast<int64_t>(dout.size()) != rank) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: a, b and out need the same rank >= 2, got " +
                                       std::to_string(da.size()) + ", " + std::to_string(db.size()) +
                                       ", " + std::to_string(dout.size()));
  }
  const int64_t M = trans_a ? da[rank - 1] : da[rank - 2];
  const int64_t K = trans_a ? da[rank - 2] : da[rank - 1];
  const int64_t Kb = trans_b ? db[rank - 1] : db[rank - 2];
  const int64_t N = trans_b ? db[rank - 2] : db[rank - 1];
  if (K != Kb || dout[rank - 2] != M || dout[rank - 1] != N) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: shapes do not chain: op(a) is " + std::to_string(M) +
                                       "x" + std::to_string(K) + ", op(b) " + std::to_string(Kb) + "x" +
                                       std::to_string(N) + ", out " + std::to_string(dout[rank - 2]) + "x" +
                                       std::to_string(dout[rank - 1]));
  }
  int64_t batch = 1, batch_b = 1;
  for (int64_t d = 0; d < rank - 2; ++d) {
    const int64_t x = da[d], y = db[d], z = dout[d];
    if (!((x == z || x == 1) && (y == z || y == 1))) {
      return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: batch dim " + std::to_string(d) + " does not broadcast: " +
                                         std::to_string(x) + ", " + std::to_string(y) + " -> " + std::to_string(z));
    }
    batch *= z;
    batch_b *= y;
  }
  float* c = out->typed_data();
  if (batch == 0 || M == 0 || N == 0) return ffi::Error::Success();
  if (K == 0) {
    for (int64_t i = 0; i < batch * M * N; ++i) c[i] = 0.0f;
    return ffi::Error::Success();
  }
  const CBLAS_TRANSPOSE ta = trans_a ? CblasTrans : CblasNoTrans, tb = trans_b ? CblasTrans : CblasNoTrans;
  const int64_t lda = da[rank - 1], ldb = db[rank - 1];
  if (batch_b == 1 && !trans_a) {  // b has no batch: every batch of a becomes rows of one GEMM
    const int64_t rows = batch * M;
    if (rows > kMaxBlasInt || N > kMaxBlasInt || K > kMaxBlasInt) {
      return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: a dimension exceeds 32-bit BLAS ints");
    }
    scipy_cblas_sgemm(CblasRowMajor, ta, tb, rows, N, K, 1.0f, a.typed_data(), lda, b.typed_data(), ldb, 0.0f, c, N);
    return ffi::Error::Success();
  }
  if (M > kMaxBlasInt || N > kMaxBlasInt || K > kMaxBlasInt) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: a dimension exceeds 32-bit BLAS ints");
  }
  // General case: one GEMM per output batch, broadcasting a size-1 batch dim of either operand.
  std::vector<int64_t> stride_a(rank - 2 > 0 ? rank - 2 : 0), stride_b(stride_a.size());
  int64_t sa = M * K, sb = K * N;
  for (int64_t d = rank - 3; d >= 0; --d) {
    stride_a[d] = da[d] == 1 ? 0 : sa;
    stride_b[d] = db[d] == 1 ? 0 : sb;
    sa *= da[d];
    sb *= db[d];
  }
  for (int64_t i = 0; i < batch; ++i) {
    int64_t rem = i, off_a = 0, off_b = 0;
    for (int64_t d = rank - 3; d >= 0; --d) {
      const int64_t idx = rem % dout[d];
      rem /= dout[d];
      off_a += idx * stride_a[d];
      off_b += idx * stride_b[d];
    }
    scipy_cblas_sgemm(CblasRowMajor, ta, tb, M, N, K, 1.0f, a.typed_data() + off_a, lda, b.typed_data() + off_b, ldb,
                      0.0f, c + i * M * N, N);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RaeNwmBlasGemm, Gemm,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("trans_a")
                                  .Attr<bool>("trans_b"));

extern "C" void rae_nwm_blas_set_num_threads(int n) { scipy_openblas_set_num_threads(n); }
