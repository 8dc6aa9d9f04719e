// CUDA kernel of regvggt::gather_append: top-k K/V rows of the current frame into the KV arena.
// Tiny, latency-bound work (B*H*n rows): one thread per 16-byte (or narrower) vector of a row,
// flat over (b, h, i, vector), so every load and store is one aligned vector access.
#include "gather_append.h"

#include <cuda_runtime.h>

namespace regvggt {
namespace {

template <typename Vec>
__global__ void gather_append_kernel(const GatherAppendParams p, int64_t nvec, int64_t total) {
  const char* __restrict__ k = static_cast<const char*>(p.k);
  const char* __restrict__ v = static_cast<const char*>(p.v);
  char* __restrict__ ak = static_cast<char*>(p.arena_k);
  char* __restrict__ av = static_cast<char*>(p.arena_v);
  for (int64_t t = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; t < total;
       t += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t c = t % nvec;
    int64_t r = t / nvec;
    const int64_t i = r % p.n;
    r /= p.n;
    const int64_t h = r % p.H;
    const int64_t b = r / p.H;
    const int64_t j = p.index[b * p.i_sb + h * p.i_sh + i * p.i_sn];
    if (j < 0 || j >= p.Sk) continue;  // out-of-range index: skip rather than fault
    const int64_t row = p.start + i;
    const Vec* ks = reinterpret_cast<const Vec*>(k + b * p.k_sb + j * p.k_ss + h * p.k_sh);
    const Vec* vs = reinterpret_cast<const Vec*>(v + b * p.v_sb + j * p.v_ss + h * p.v_sh);
    Vec* kd = reinterpret_cast<Vec*>(ak + b * p.ak_sb + h * p.ak_sh + row * p.ak_sc);
    Vec* vd = reinterpret_cast<Vec*>(av + b * p.av_sb + h * p.av_sh + row * p.av_sc);
    kd[c] = ks[c];
    vd[c] = vs[c];
  }
}

bool aligned_to(const GatherAppendParams& p, int64_t w) {
  const int64_t values[] = {
      p.row_bytes, p.k_sb, p.k_ss, p.k_sh, p.v_sb, p.v_ss, p.v_sh, p.ak_sb, p.ak_sh, p.ak_sc,
      p.av_sb, p.av_sh, p.av_sc,
      static_cast<int64_t>(reinterpret_cast<uintptr_t>(p.k)),
      static_cast<int64_t>(reinterpret_cast<uintptr_t>(p.v)),
      static_cast<int64_t>(reinterpret_cast<uintptr_t>(p.arena_k)),
      static_cast<int64_t>(reinterpret_cast<uintptr_t>(p.arena_v)),
  };
  for (int64_t x : values) {
    if (x % w != 0) return false;
  }
  return true;
}

template <typename Vec>
void launch(const GatherAppendParams& p, cudaStream_t stream) {
  const int64_t nvec = p.row_bytes / static_cast<int64_t>(sizeof(Vec));
  const int64_t total = p.B * p.H * p.n * nvec;
  constexpr int kThreads = 128;
  const int64_t blocks = (total + kThreads - 1) / kThreads;
  const unsigned grid = static_cast<unsigned>(blocks < 4096 ? blocks : 4096);  // grid-stride beyond
  gather_append_kernel<Vec><<<grid, kThreads, 0, stream>>>(p, nvec, total);
}

}  // namespace

const char* gather_append_cuda_launch(const GatherAppendParams& p, void* stream_ptr) {
  if (p.B * p.H * p.n == 0 || p.row_bytes == 0) return nullptr;
  cudaStream_t stream = static_cast<cudaStream_t>(stream_ptr);
  // widest vector that every base pointer, stride and the row length allow
  if (aligned_to(p, 16)) {
    launch<uint4>(p, stream);
  } else if (aligned_to(p, 8)) {
    launch<uint2>(p, stream);
  } else if (aligned_to(p, 4)) {
    launch<unsigned int>(p, stream);
  } else if (aligned_to(p, 2)) {
    launch<unsigned short>(p, stream);
  } else {
    launch<unsigned char>(p, stream);
  }
  const cudaError_t err = cudaGetLastError();
  return err == cudaSuccess ? nullptr : cudaGetErrorString(err);
}

}  // namespace regvggt
