// Launcher of the CUDA gather-append kernel: raw pointers, sizes and strides only,
// so gather_append_cuda.cu compiles with nvcc alone (no torch headers).
#pragma once

#include <cstdint>

namespace regvggt {

// Copy row index[b,h,i] of k/v (B,Sk,H,D) to row start+i of arena_k/arena_v (B,H,C,D).
// Rows are row_bytes contiguous bytes; the copy is dtype-agnostic (arena dtype == k dtype).
struct GatherAppendParams {
  const void* k;
  const void* v;
  const int64_t* index;  // (B,H,n), element strides below
  void* arena_k;
  void* arena_v;
  int64_t B, H, Sk, n, start, row_bytes;
  int64_t k_sb, k_ss, k_sh;     // byte strides of k over (B, Sk, H)
  int64_t v_sb, v_ss, v_sh;     // byte strides of v over (B, Sk, H)
  int64_t ak_sb, ak_sh, ak_sc;  // byte strides of arena_k over (B, H, C)
  int64_t av_sb, av_sh, av_sc;  // byte strides of arena_v over (B, H, C)
  int64_t i_sb, i_sh, i_sn;     // element strides of index over (B, H, n)
};

// Enqueues the copy on `stream` (a cudaStream_t). Indices outside [0, Sk) are
// skipped on the device (their arena rows are left as they were): checking them
// on the host would need a device sync. Returns nullptr on success, else the
// CUDA error string.
const char* gather_append_cuda_launch(const GatherAppendParams& p, void* stream);

}  // namespace regvggt
