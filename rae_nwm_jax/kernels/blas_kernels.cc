// float32 kernels for XLA:CPU through a CBLAS sgemm (MKL or OpenBLAS), as XLA FFI handlers.
// Built and loaded by rae_nwm_jax/kernels/blas.py; see that file for the contracts. The library is
// not linked: blas.py opens it and hands its entry points to RaeNwmBlasInit before the first call.
//
// RaeNwmBlasGemm:  out[*batch, M, N] = op(a)[*batch, M, K] @ op(b)[*batch, K, N],  op(x) = x or x^T
//   a and b have the same rank r >= 2; the leading r - 2 dims are batch dims that broadcast (each is
//   either equal or 1 in one operand), which is what vmap_method="expand_dims" hands over. When b has
//   no batch (all ones) and a is not transposed, every batch of a is folded into the rows of one GEMM.
//   With a library that runs each call on one thread (MKL's sequential layer) the GEMMs are split
//   into row (or column) blocks over XLA's intra-op thread pool; OpenBLAS threads its own calls.
//
// RaeNwmBlasAttention:  out[n, i, h, :] = softmax_j(q[n, i, h, :] . k[n, j, h, :] / sqrt(d)) v[n, j, h, :]
//   q [..., Lq, H, d], k and v [..., Lk, H, d] (the same leading dims, folded into one batch); one
//   (batch, head) pair at a time, so its [Lq, Lk] logits stay in cache: two strided single-threaded
//   GEMMs (no transposes: the head is a column block of ld H*d) around a vectorised row softmax, the
//   pairs spread over XLA's intra-op thread pool.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kMaxBlasInt = 2147483647;
constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;  // the CBLAS enum values

// The library's entry points (RaeNwmBlasInit). sgemm has the CBLAS signature, enums as ints.
using Sgemm = void (*)(int, int, int, int, int, int, float, const float*, int, const float*, int, float, float*, int);
struct Blas {
  Sgemm sgemm = nullptr;
  int (*get_threads)() = nullptr;           // process-wide thread count (OpenBLAS)
  void (*set_threads)(int) = nullptr;
  int (*set_threads_local)(int) = nullptr;  // this thread's count, returns the previous one (MKL)
  bool split = false;                       // one thread per call: we split GEMMs over XLA's pool
};
Blas blas;

// body(i) for i in [0, n) on XLA's intra-op pool: helpers take indices from a shared counter and the
// caller works too, then waits only for indices already taken, so it finishes even if no helper
// ever starts (a late helper finds the counter spent and returns without touching body).
template <typename Body>
void ParallelFor(ffi::ThreadPool& pool, int64_t n, const Body& body) {
  if (n <= 0) return;
  struct State {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto state = std::make_shared<State>();
  const Body* b = &body;
  auto work = [state, b, n]() {
    for (int64_t i = state->next.fetch_add(1); i < n; i = state->next.fetch_add(1)) {
      (*b)(i);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), n) - 1;
  for (int64_t i = 0; i < helpers; ++i) {
    auto task = work;
    pool.Schedule(std::move(task));
  }
  work();
  while (state->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

// One thread for this thread's BLAS calls while alive (MKL's per-thread count; no-op otherwise).
class LocalSingleThread {
 public:
  LocalSingleThread() : saved_(blas.set_threads_local ? blas.set_threads_local(1) : 0) {}
  ~LocalSingleThread() {
    if (blas.set_threads_local) blas.set_threads_local(saved_);
  }

 private:
  int saved_;
};

// C[M, N] (ldc) = op(A) op(B) in one call: single-threaded with a per-thread count (MKL); OpenBLAS
// threads its own calls.
void CallSgemm(bool ta, bool tb, int64_t M, int64_t N, int64_t K, const float* A, int64_t lda, const float* B,
               int64_t ldb, float* C, int64_t ldc) {
  LocalSingleThread single;
  blas.sgemm(kRowMajor, ta ? kTrans : kNoTrans, tb ? kTrans : kNoTrans, M, N, K, 1.0f, A, lda, B, ldb, 0.0f, C, ldc);
}

// The same GEMM; with blas.split, in blocks of rows (or of columns when there are too few rows) over
// the pool, each block one single-threaded call.
void SplitGemm(ffi::ThreadPool& pool, bool ta, bool tb, int64_t M, int64_t N, int64_t K, const float* A, int64_t lda,
               const float* B, int64_t ldb, float* C, int64_t ldc) {
  const int64_t threads = blas.split ? std::max<int64_t>(pool.num_threads(), 1) : 1;
  constexpr int64_t kMinMacs = int64_t{1} << 21, kRowBlock = 16, kColBlock = 64;
  if (threads == 1 || M * N * K < kMinMacs || (M < threads * kRowBlock && N < threads * kColBlock)) {
    CallSgemm(ta, tb, M, N, K, A, lda, B, ldb, C, ldc);
    return;
  }
  const bool by_rows = M >= threads * kRowBlock;
  const int64_t extent = by_rows ? M : N, unit = by_rows ? kRowBlock : kColBlock;
  const int64_t step = (extent / threads + unit - 1) / unit * unit;  // a multiple of unit
  const int64_t blocks = (extent + step - 1) / step;
  ParallelFor(pool, blocks, [&](int64_t i) {
    const int64_t lo = i * step, len = std::min(step, extent - lo);
    if (by_rows) {
      CallSgemm(ta, tb, len, N, K, A + (ta ? lo : lo * lda), lda, B, ldb, C + lo * ldc, ldc);
    } else {
      CallSgemm(ta, tb, M, len, K, A, lda, B + (tb ? lo * ldb : lo), ldb, C + lo, ldc);
    }
  });
}

ffi::Error Gemm(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> a, ffi::Buffer<ffi::F32> b,
                ffi::ResultBuffer<ffi::F32> out, bool trans_a, bool trans_b) {
  if (blas.sgemm == nullptr) return ffi::Error::Internal("rae_nwm_blas_gemm: RaeNwmBlasInit was not called");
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
  const int64_t lda = da[rank - 1], ldb = db[rank - 1];
  if (batch_b == 1 && !trans_a) {  // b has no batch: every batch of a becomes rows of one GEMM
    const int64_t rows = batch * M;
    if (rows > kMaxBlasInt || N > kMaxBlasInt || K > kMaxBlasInt) {
      return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: a dimension exceeds 32-bit BLAS ints");
    }
    SplitGemm(pool, trans_a, trans_b, rows, N, K, a.typed_data(), lda, b.typed_data(), ldb, c, N);
    return ffi::Error::Success();
  }
  if (M > kMaxBlasInt || N > kMaxBlasInt || K > kMaxBlasInt) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_gemm: a dimension exceeds 32-bit BLAS ints");
  }
  // General case: one GEMM per output batch, broadcasting a size-1 batch dim of either operand.
  std::vector<int64_t> stride_a(rank - 2), stride_b(rank - 2);
  int64_t sa = M * K, sb = K * N;
  for (int64_t d = rank - 3; d >= 0; --d) {
    stride_a[d] = da[d] == 1 ? 0 : sa;
    stride_b[d] = db[d] == 1 ? 0 : sb;
    sa *= da[d];
    sb *= db[d];
  }
  auto offsets = [&](int64_t i) {  // output batch i -> offsets into a and b
    int64_t rem = i, off_a = 0, off_b = 0;
    for (int64_t d = rank - 3; d >= 0; --d) {
      const int64_t idx = rem % dout[d];
      rem /= dout[d];
      off_a += idx * stride_a[d];
      off_b += idx * stride_b[d];
    }
    return std::pair<int64_t, int64_t>(off_a, off_b);
  };
  if (blas.split && batch >= pool.num_threads()) {  // whole single-threaded GEMMs, one per task
    ParallelFor(pool, batch, [&](int64_t i) {
      const auto [off_a, off_b] = offsets(i);
      CallSgemm(trans_a, trans_b, M, N, K, a.typed_data() + off_a, lda, b.typed_data() + off_b, ldb, c + i * M * N, N);
    });
  } else {
    for (int64_t i = 0; i < batch; ++i) {
      const auto [off_a, off_b] = offsets(i);
      SplitGemm(pool, trans_a, trans_b, M, N, K, a.typed_data() + off_a, lda, b.typed_data() + off_b, ldb,
                c + i * M * N, N);
    }
  }
  return ffi::Error::Success();
}

// exp(x) for x <= 0 to ~2 ulp: x = n ln2 + r with |r| <= ln2/2 (Cody-Waite), a degree-7 Taylor
// polynomial for e^r (truncation < 1e-8), 2^n from the exponent bits; below -87 it is 0. Plain
// arithmetic so the loop below vectorizes (target_clones picks AVX-512 / AVX2 / SSE at load time).
__attribute__((target_clones("avx512f", "avx2", "default")))
void SoftmaxRowsInPlace(float* s, int64_t rows, int64_t cols, int64_t ld, float* row_sums) {
  const float shifter = 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
  int32_t shifter_bits;
  std::memcpy(&shifter_bits, &shifter, 4);
  for (int64_t i = 0; i < rows; ++i) {
    float* r = s + i * ld;
    float m = -INFINITY;
#pragma omp simd reduction(max : m)
    for (int64_t j = 0; j < cols; ++j) m = r[j] > m ? r[j] : m;
    float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
    for (int64_t j = 0; j < cols; ++j) {
      float x = r[j] - m;
      x = x < -87.0f ? -87.0f : x;
      float t = x * 1.44269504088896341f + shifter;
      float n = t - shifter;
      float y = x - n * 0.693145751953125f;  // ln2 split in a high part exact in float...
      y = y - n * 1.428606765330187e-06f;    // ...and the rest
      float p = 1.0f / 5040.0f;
      p = p * y + 1.0f / 720.0f;
      p = p * y + 1.0f / 120.0f;
      p = p * y + 1.0f / 24.0f;
      p = p * y + 1.0f / 6.0f;
      p = p * y + 0.5f;
      p = p * y + 1.0f;
      p = p * y + 1.0f;
      int32_t tb;
      std::memcpy(&tb, &t, 4);
      int32_t e = (tb - shifter_bits + 127) << 23;
      float scale;
      std::memcpy(&scale, &e, 4);
      float v = p * scale;
      v = x <= -87.0f ? 0.0f : v;
      r[j] = v;
      sum += v;
    }
    row_sums[i] = sum;
  }
}

// While any attention kernel runs on several threads, a library with only a process-wide thread count
// (OpenBLAS) runs single-threaded: its GEMMs are issued from several threads at once (one (batch,
// head) pair each), and its own pool would make them contend (8x slower). Counted under a mutex so
// overlapping kernels restore the count the first one found. MKL uses LocalSingleThread instead.
class SingleThreadedBlas {
 public:
  explicit SingleThreadedBlas(bool on) : on_(on && blas.set_threads != nullptr) {
    if (!on_) return;
    std::lock_guard<std::mutex> lock(mu_);
    if (active_++ == 0) {
      saved_ = blas.get_threads();
      blas.set_threads(1);
    }
  }
  ~SingleThreadedBlas() {
    if (!on_) return;
    std::lock_guard<std::mutex> lock(mu_);
    if (--active_ == 0) blas.set_threads(saved_);
  }

 private:
  bool on_;
  static inline std::mutex mu_;
  static inline int active_ = 0, saved_ = 1;
};

ffi::Error Attention(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k, ffi::Buffer<ffi::F32> v,
                     ffi::ResultBuffer<ffi::F32> out) {
  if (blas.sgemm == nullptr) return ffi::Error::Internal("rae_nwm_blas_attention: RaeNwmBlasInit was not called");
  auto dq = q.dimensions(), dk = k.dimensions(), dv = v.dimensions();
  const int64_t rank = static_cast<int64_t>(dq.size());
  if (rank < 3 || static_cast<int64_t>(dk.size()) != rank || static_cast<int64_t>(dv.size()) != rank) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_attention: q, k, v need the same rank >= 3");
  }
  const int64_t heads = dq[rank - 2], d = dq[rank - 1], lq = dq[rank - 3], lk = dk[rank - 3];
  int64_t batch = 1;
  for (int64_t i = 0; i < rank - 3; ++i) {
    if (dk[i] != dq[i] || dv[i] != dq[i]) {
      return ffi::Error::InvalidArgument("rae_nwm_blas_attention: q, k, v leading dims differ at dim " + std::to_string(i));
    }
    batch *= dq[i];
  }
  if (dk[rank - 2] != heads || dk[rank - 1] != d || dv[rank - 3] != lk || dv[rank - 2] != heads || dv[rank - 1] != d) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_attention: k and v must be [..., Lk, H, d] with q's H and d");
  }
  if (lq > kMaxBlasInt || lk > kMaxBlasInt || heads * d > kMaxBlasInt) {
    return ffi::Error::InvalidArgument("rae_nwm_blas_attention: a dimension exceeds 32-bit BLAS ints");
  }
  const int64_t pairs = batch * heads, ld = heads * d;
  if (pairs == 0 || lq == 0 || d == 0) return ffi::Error::Success();
  if (lk == 0) {
    std::memset(out->typed_data(), 0, sizeof(float) * batch * lq * ld);
    return ffi::Error::Success();
  }
  const float* qp = q.typed_data();
  const float* kp = k.typed_data();
  const float* vp = v.typed_data();
  float* op = out->typed_data();
  const float scale = 1.0f / std::sqrt(static_cast<float>(d));

  SingleThreadedBlas single(std::min<int64_t>(pool.num_threads(), pairs) > 1);
  ParallelFor(pool, pairs, [&](int64_t p) {
    thread_local std::vector<float> scratch;  // the pool's threads live on: reused across calls
    if (scratch.size() < static_cast<size_t>(lq * lk + lq)) scratch.resize(lq * lk + lq);
    float* s = scratch.data();
    float* sums = s + lq * lk;
    const int64_t b = p / heads, h = p % heads;
    const float* qh = qp + b * lq * ld + h * d;
    const float* kh = kp + b * lk * ld + h * d;
    const float* vh = vp + b * lk * ld + h * d;
    float* oh = op + b * lq * ld + h * d;
    LocalSingleThread one_thread;
    blas.sgemm(kRowMajor, kNoTrans, kTrans, lq, lk, d, scale, qh, ld, kh, ld, 0.0f, s, lk);
    SoftmaxRowsInPlace(s, lq, lk, lk, sums);
    blas.sgemm(kRowMajor, kNoTrans, kNoTrans, lq, d, lk, 1.0f, s, lk, vh, ld, 0.0f, oh, ld);
    for (int64_t i = 0; i < lq; ++i) {
      const float inv = 1.0f / sums[i];
      for (int64_t j = 0; j < d; ++j) oh[i * ld + j] *= inv;
    }
  });
  return ffi::Error::Success();
}

}  // namespace

// Called once by blas.py before any handler runs: the library's sgemm, and either a process-wide
// thread count (get/set, OpenBLAS) or a per-thread one (set_local, MKL); split = the library runs
// each call on one thread, so GEMMs are split over XLA's pool here.
extern "C" void RaeNwmBlasInit(void* sgemm, void* get_threads, void* set_threads, void* set_threads_local, int split) {
  blas.sgemm = reinterpret_cast<Sgemm>(sgemm);
  blas.get_threads = reinterpret_cast<int (*)()>(get_threads);
  blas.set_threads = reinterpret_cast<void (*)(int)>(set_threads);
  blas.set_threads_local = reinterpret_cast<int (*)(int)>(set_threads_local);
  blas.split = split != 0;
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(RaeNwmBlasAttention, Attention,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(RaeNwmBlasGemm, Gemm,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("trans_a")
                                  .Attr<bool>("trans_b"));
