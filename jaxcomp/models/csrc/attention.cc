// Fused multi-head attention for XLA CPU: softmax(q k^T * scale) v without the (T, T) scores.
//
// XLA CPU lowers attention to two batched matmuls around a softmax, so at 2443 tokens every
// ViT-S block writes and reads a 143 MB score tensor several times and the block becomes
// memory-bound (about 2.5x torch's fused `scaled_dot_product_attention` on AVX-512). This kernel
// is the flash-attention forward (Dao et al. 2022, Alg. 1): query blocks of BQ rows stream over
// key blocks of BK keys with an online softmax, so a block's scores (BQ x BK floats, 16 KB) stay
// in L1/L2. Written with GCC vector extensions (16 floats), not intrinsics, so it builds on any
// x86-64 or arm64 that g++ targets; -march=native picks the widest registers there.
//
// The XLA FFI handler `jaxcomp_attention` takes q, k, v as f32[..., T, D] (row-major, the same
// leading dims) and an f32 attribute `scale`, and writes f32[..., T, D]. Work is split over
// (leading index, query block) tasks on XLA's intra-op thread pool.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

typedef float v16 __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));

constexpr int kBQ = 64;   // query rows per task (4-row register tiles); 32: 15% slower
constexpr int kBK = 128;  // keys per block: the block's scores are kBQ x kBK floats (16 KB)

inline v16 splat(float x) { return v16{} + x; }

inline v16 load(const float* p) {
  v16 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline void store(float* p, v16 v) { std::memcpy(p, &v, sizeof(v)); }

// exp(x) for x <= 0 (scores minus their running maximum): Cephes' expf range reduction and
// degree-6 polynomial, relative error about 2e-7; below -87.3 it returns 0 (exp underflows).
inline v16 exp_nonpos(v16 x) {
  const v16 lo = splat(-87.33654f);
  const v16i zm = x < lo;
  x = x < lo ? lo : x;
  v16 t = x * 1.44269504088896341f;
  v16i n = __builtin_convertvector(t - 0.5f, v16i);  // t <= 0: truncation toward 0 of t - 0.5
  v16 nf = __builtin_convertvector(n, v16);
  v16 r = x - nf * 0.693359375f - nf * -2.12194440e-4f;
  v16 p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  v16i bits = (n + 127) << 23;
  v16 scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  v16 out = p * scale;
  v16i ob;
  std::memcpy(&ob, &out, sizeof(ob));
  ob &= ~zm;
  std::memcpy(&out, &ob, sizeof(out));
  return out;
}

inline float hmax(v16 v) {
  float m = v[0];
  for (int i = 1; i < 16; ++i) m = std::max(m, v[i]);
  return m;
}

inline float hsum(v16 v) {
  float s = 0.f;
  for (int i = 0; i < 16; ++i) s += v[i];
  return s;
}

// One task: rows [q0, q0 + nq) of one (T, D) head; kt is its keys transposed in key blocks,
// (tp / kBK, D, kBK) with tp >= T a multiple of kBK and zero keys past T (each block is one
// contiguous 32 KB: a strided (D, tp) layout touched 64 pages per block). D is a multiple of 16.
template <int D>
void attend_block(const float* q, const float* kt, const float* v, float* o, int64_t T,
                  int64_t tp, int64_t q0, int nq, float scale) {
  constexpr int DV = D / 16;
  alignas(64) float qs[kBQ][D];     // scaled queries, zero rows past nq
  alignas(64) float s[kBQ][kBK];    // the block's scores, then its probabilities
  alignas(64) float acc[kBQ][D];    // unnormalised output
  float m[kBQ], l[kBQ];
  for (int i = 0; i < kBQ; ++i) {
    for (int d = 0; d < D; ++d) qs[i][d] = i < nq ? q[(q0 + i) * D + d] * scale : 0.f;
    for (int d = 0; d < D; ++d) acc[i][d] = 0.f;
    m[i] = -INFINITY;
    l[i] = 0.f;
  }
  for (int64_t k0 = 0; k0 < T; k0 += kBK) {
    const int nk = (int)std::min<int64_t>(kBK, T - k0);
    // s = qs kt: 4 rows x 64 columns of accumulators (16 registers) per pass.
    for (int i = 0; i < kBQ; i += 4) {
      for (int j = 0; j < kBK; j += 64) {
        v16 a[4][4] = {};
        for (int d = 0; d < D; ++d) {
          const float* kd = kt + (k0 * D + d * kBK) + j;
          v16 b0 = load(kd), b1 = load(kd + 16), b2 = load(kd + 32), b3 = load(kd + 48);
          for (int r = 0; r < 4; ++r) {
            v16 x = splat(qs[i + r][d]);
            a[r][0] += x * b0;
            a[r][1] += x * b1;
            a[r][2] += x * b2;
            a[r][3] += x * b3;
          }
        }
        for (int r = 0; r < 4; ++r)
          for (int c = 0; c < 4; ++c) store(&s[i + r][j + 16 * c], a[r][c]);
      }
    }
    // Online softmax (Alg. 1 lines 9-11): new running max, rescale what came before.
    for (int i = 0; i < kBQ; ++i) {
      for (int j = nk; j < kBK; ++j) s[i][j] = -INFINITY;
      v16 mx = load(&s[i][0]);
      for (int j = 16; j < kBK; j += 16) {
        v16 x = load(&s[i][j]);
        mx = x > mx ? x : mx;
      }
      const float m_new = std::max(m[i], hmax(mx));
      const float corr = m[i] == -INFINITY ? 0.f : std::exp(m[i] - m_new);
      v16 sum = {};
      const v16 mn = splat(m_new);
      for (int j = 0; j < kBK; j += 16) {
        v16 p = exp_nonpos(load(&s[i][j]) - mn);
        store(&s[i][j], p);
        sum += p;
      }
      l[i] = l[i] * corr + hsum(sum);
      m[i] = m_new;
      const v16 cv = splat(corr);
      for (int d = 0; d < D; d += 16) store(&acc[i][d], load(&acc[i][d]) * cv);
    }
    // acc += p v: 4 rows x D columns of accumulators per pass.
    for (int i = 0; i < kBQ; i += 4) {
      v16 a[4][DV];
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < DV; ++c) a[r][c] = load(&acc[i + r][16 * c]);
      for (int j = 0; j < nk; ++j) {
        v16 b[DV];
        for (int c = 0; c < DV; ++c) b[c] = load(&v[(k0 + j) * D + 16 * c]);
        for (int r = 0; r < 4; ++r) {
          v16 x = splat(s[i + r][j]);
          for (int c = 0; c < DV; ++c) a[r][c] += x * b[c];
        }
      }
      for (int r = 0; r < 4; ++r)
        for (int c = 0; c < DV; ++c) store(&acc[i + r][16 * c], a[r][c]);
    }
  }
  for (int i = 0; i < nq; ++i) {
    const float inv = 1.f / l[i];
    for (int d = 0; d < D; ++d) o[(q0 + i) * D + d] = acc[i][d] * inv;
  }
}

using BlockFn = void (*)(const float*, const float*, const float*, float*, int64_t, int64_t,
                         int64_t, int, float);

struct Work {
  BlockFn fn;
  const float *q, *k, *v;
  float* o;
  int64_t N, T, D, tp, qblocks, tasks;  // tasks: N transposes, then N * qblocks blocks
  float scale;
  std::unique_ptr<float[]> kt;           // (N, tp / kBK, D, kBK): the keys, transposed
  std::unique_ptr<std::atomic<bool>[]> transposed;
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> done{0};
  std::mutex mu;
  std::condition_variable cv;

  // Takes tasks until none is left; the last to finish one wakes the caller.
  void run() {
    for (int64_t t; (t = next.fetch_add(1)) < tasks;) {
      if (t < N) {
        transpose(t);
      } else {
        const int64_t n = (t - N) / qblocks, b = (t - N) % qblocks;
        const int64_t q0 = b * kBQ;
        const int nq = (int)std::min<int64_t>(kBQ, T - q0);
        const int64_t off = n * T * D;
        // Head n's transpose was taken before this task (tasks go out in order): it is
        // running or done, so this wait ends.
        while (!transposed[n].load(std::memory_order_acquire)) std::this_thread::yield();
        fn(q + off, kt.get() + n * D * tp, v + off, o + off, T, tp, q0, nq, scale);
      }
      if (done.fetch_add(1) + 1 == tasks) {
        std::lock_guard<std::mutex> lock(mu);
        cv.notify_all();
      }
    }
  }

  void transpose(int64_t n) {
    const float* src = k + n * T * D;
    float* dst = kt.get() + n * D * tp;
    for (int64_t j = 0; j < tp; ++j) {
      float* col = dst + (j / kBK) * D * kBK + j % kBK;
      for (int64_t d = 0; d < D; ++d) col[d * kBK] = j < T ? src[j * D + d] : 0.f;
    }
    transposed[n].store(true, std::memory_order_release);
  }
};

ffi::Error AttentionImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                         ffi::Buffer<ffi::F32> v, ffi::ResultBuffer<ffi::F32> o, float scale) {
  auto dims = q.dimensions();
  if (dims.size() < 2) return ffi::Error::InvalidArgument("attention: q must be [..., T, D]");
  if (k.dimensions().size() != dims.size() || v.dimensions().size() != dims.size())
    return ffi::Error::InvalidArgument("attention: q, k and v must have the same rank");
  for (size_t i = 0; i < dims.size(); ++i)
    if (k.dimensions()[i] != dims[i] || v.dimensions()[i] != dims[i])
      return ffi::Error::InvalidArgument("attention: q, k and v must have the same shape");
  const int64_t T = dims[dims.size() - 2], D = dims[dims.size() - 1];
  int64_t N = 1;
  for (size_t i = 0; i + 2 < dims.size(); ++i) N *= dims[i];
  BlockFn fn = nullptr;
  switch (D) {
    case 32: fn = attend_block<32>; break;
    case 64: fn = attend_block<64>; break;
    case 128: fn = attend_block<128>; break;
    default: return ffi::Error::InvalidArgument("attention: head dim must be 32, 64 or 128");
  }
  if (N == 0 || T == 0) return ffi::Error::Success();
  auto work = std::make_shared<Work>();
  work->fn = fn;
  work->q = q.typed_data();
  work->k = k.typed_data();
  work->v = v.typed_data();
  work->o = o->typed_data();
  work->N = N;
  work->T = T;
  work->D = D;
  work->tp = (T + kBK - 1) / kBK * kBK;
  work->qblocks = (T + kBQ - 1) / kBQ;
  work->tasks = N + N * work->qblocks;
  work->kt.reset(new float[N * D * work->tp]);
  work->transposed.reset(new std::atomic<bool>[N]);
  for (int64_t n = 0; n < N; ++n) work->transposed[n].store(false);
  work->scale = scale;
  // Helpers on the pool share the tasks with this thread; one that starts after all are taken
  // returns at once (it holds the shared state, not this frame), so a busy pool cannot stall us.
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->tasks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->run(); });
  work->run();
  std::unique_lock<std::mutex> lock(work->mu);
  work->cv.wait(lock, [&] { return work->done.load() == work->tasks; });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxcompAttention, AttentionImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("scale"));
