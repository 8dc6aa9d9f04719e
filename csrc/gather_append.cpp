// regvggt::gather_append: write the chosen K/V rows of the current frame into the KV arena.
//
//   k, v     (B, Sk, H, D)   any strides
//   index    (B, H, n)       int64, values in [0, Sk)
//   arena_k, arena_v (B, H, C, D), same dtype as k, unit stride in D, mutated in place:
//   arena[b, h, start + i] = k[b, index[b, h, i], h]   for i < n   (same for v)
//
// Semantics = regvggt.reference.gather_append_reference. Schema, argument checks
// and the CPU kernel live here; the CUDA kernel is in gather_append_cuda.cu.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <string>

#include "gather_append.h"

#ifdef REGVGGT_WITH_CUDA
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#endif

namespace regvggt {
namespace {

std::string dtype_name(const at::Tensor& t) {
  switch (t.scalar_type()) {
    case at::kHalf: return "torch.float16";
    case at::kBFloat16: return "torch.bfloat16";
    case at::kFloat: return "torch.float32";
    case at::kDouble: return "torch.float64";
    case at::kLong: return "torch.int64";
    case at::kInt: return "torch.int32";
    default: return std::string("torch.") + c10::toString(t.scalar_type());
  }
}

// Shapes, dtypes, devices and the written row range; index values are checked
// by the CPU kernel (the CUDA kernel skips out-of-range rows instead of syncing).
void check_args(const at::Tensor& k, const at::Tensor& v, const at::Tensor& index,
                const at::Tensor& arena_k, const at::Tensor& arena_v, int64_t start) {
  TORCH_CHECK_VALUE(k.dim() == 4, "gather_append: k must be 4-D (B, Sk, H, D), got shape ", k.sizes());
  TORCH_CHECK_VALUE(v.sizes() == k.sizes(), "gather_append: v must have k's shape ", k.sizes(), ", got ",
                    v.sizes());
  const int64_t B = k.size(0), H = k.size(2), D = k.size(3);
  TORCH_CHECK_TYPE(index.scalar_type() == at::kLong, "gather_append: index must be torch.int64, got ",
                   dtype_name(index));
  TORCH_CHECK_VALUE(index.dim() == 3 && index.size(0) == B && index.size(1) == H,
                    "gather_append: index must be (B, H, n) = (", B, ", ", H, ", n), got shape ", index.sizes());
  TORCH_CHECK_VALUE(arena_k.dim() == 4 && arena_k.size(0) == B && arena_k.size(1) == H && arena_k.size(3) == D,
                    "gather_append: arena_k must be (B, H, C, D) = (", B, ", ", H, ", C, ", D, "), got shape ",
                    arena_k.sizes());
  TORCH_CHECK_VALUE(arena_v.sizes() == arena_k.sizes(), "gather_append: arena_v must have arena_k's shape ",
                    arena_k.sizes(), ", got ", arena_v.sizes());
  TORCH_CHECK_TYPE(v.scalar_type() == k.scalar_type(), "gather_append: v must have k's dtype ", dtype_name(k),
                   ", got ", dtype_name(v));
  TORCH_CHECK_TYPE(arena_k.scalar_type() == k.scalar_type(), "gather_append: arena_k must have k's dtype ",
                   dtype_name(k), ", got ", dtype_name(arena_k));
  TORCH_CHECK_TYPE(arena_v.scalar_type() == k.scalar_type(), "gather_append: arena_v must have k's dtype ",
                   dtype_name(k), ", got ", dtype_name(arena_v));
  const std::pair<const char*, const at::Tensor*> others[] = {
      {"v", &v}, {"index", &index}, {"arena_k", &arena_k}, {"arena_v", &arena_v}};
  for (const auto& [name, t] : others) {
    TORCH_CHECK_VALUE(t->device() == k.device(), "gather_append: ", name, " must be on k's device ", k.device(),
                      ", got ", t->device());
  }
  TORCH_CHECK_VALUE(arena_k.stride(3) == 1 && arena_v.stride(3) == 1,
                    "gather_append: arena_k and arena_v need a unit stride in D, got strides ", arena_k.strides(),
                    " and ", arena_v.strides());
  const int64_t n = index.size(2), C = arena_k.size(2);
  TORCH_CHECK_VALUE(start >= 0, "gather_append: start must be >= 0, got ", start);
  // n <= C - start, not start + n <= C: a huge start would overflow the sum and pass
  TORCH_CHECK_VALUE(n <= C - start, "gather_append: rows [start, start + n) with start = ", start, " and n = ", n,
                    " exceed the arena capacity C = ", C);
}

void gather_append_cpu(const at::Tensor& k, const at::Tensor& v, const at::Tensor& index,
                       const at::Tensor& arena_k, const at::Tensor& arena_v, int64_t start) {
  check_args(k, v, index, arena_k, arena_v, start);
  const int64_t B = k.size(0), Sk = k.size(1), H = k.size(2), D = k.size(3), n = index.size(2);
  if (B * H * n == 0 || D == 0) return;
  const int64_t* idx = index.const_data_ptr<int64_t>();
  const int64_t isb = index.stride(0), ish = index.stride(1), isn = index.stride(2);
  // validate every index before writing anything, so a bad call leaves the arena intact
  int64_t lo = Sk, hi = -1;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t h = 0; h < H; ++h)
      for (int64_t i = 0; i < n; ++i) {
        const int64_t j = idx[b * isb + h * ish + i * isn];
        lo = std::min(lo, j);
        hi = std::max(hi, j);
      }
  TORCH_CHECK_VALUE(lo >= 0 && hi < Sk, "gather_append: index values must be in [0, Sk) = [0, ", Sk,
                    "), got min ", lo, " and max ", hi);

  const int64_t es = k.element_size();
  const size_t row_bytes = static_cast<size_t>(D * es);
  auto copy_rows = [&](const at::Tensor& src, const at::Tensor& dst, int64_t b, int64_t h) {
    const char* s = static_cast<const char*>(src.const_data_ptr());
    char* d = static_cast<char*>(dst.data_ptr());
    const int64_t ssd = src.stride(3) * es;
    for (int64_t i = 0; i < n; ++i) {
      const int64_t j = idx[b * isb + h * ish + i * isn];
      const char* from = s + (b * src.stride(0) + j * src.stride(1) + h * src.stride(2)) * es;
      char* to = d + (b * dst.stride(0) + h * dst.stride(1) + (start + i) * dst.stride(2)) * es;
      if (ssd == es) {
        std::memcpy(to, from, row_bytes);
      } else {
        for (int64_t e = 0; e < D; ++e) std::memcpy(to + e * es, from + e * ssd, es);
      }
    }
  };
  at::parallel_for(0, B * H, 16, [&](int64_t begin, int64_t end) {
    for (int64_t bh = begin; bh < end; ++bh) {
      copy_rows(k, arena_k, bh / H, bh % H);
      copy_rows(v, arena_v, bh / H, bh % H);
    }
  });
}

#ifdef REGVGGT_WITH_CUDA
void gather_append_cuda(const at::Tensor& k, const at::Tensor& v, const at::Tensor& index,
                        const at::Tensor& arena_k, const at::Tensor& arena_v, int64_t start) {
  check_args(k, v, index, arena_k, arena_v, start);
  const c10::cuda::CUDAGuard guard(k.device());
  // the kernel moves whole rows as vectors: rows of k/v must be contiguous in D
  const at::Tensor kc = k.stride(3) == 1 ? k : k.contiguous();
  const at::Tensor vc = v.stride(3) == 1 ? v : v.contiguous();
  const int64_t es = k.element_size();
  GatherAppendParams p{};
  p.k = kc.const_data_ptr();
  p.v = vc.const_data_ptr();
  p.index = index.const_data_ptr<int64_t>();
  p.arena_k = arena_k.data_ptr();
  p.arena_v = arena_v.data_ptr();
  p.B = k.size(0);
  p.H = k.size(2);
  p.Sk = k.size(1);
  p.n = index.size(2);
  p.start = start;
  p.row_bytes = k.size(3) * es;
  p.k_sb = kc.stride(0) * es, p.k_ss = kc.stride(1) * es, p.k_sh = kc.stride(2) * es;
  p.v_sb = vc.stride(0) * es, p.v_ss = vc.stride(1) * es, p.v_sh = vc.stride(2) * es;
  p.ak_sb = arena_k.stride(0) * es, p.ak_sh = arena_k.stride(1) * es, p.ak_sc = arena_k.stride(2) * es;
  p.av_sb = arena_v.stride(0) * es, p.av_sh = arena_v.stride(1) * es, p.av_sc = arena_v.stride(2) * es;
  p.i_sb = index.stride(0), p.i_sh = index.stride(1), p.i_sn = index.stride(2);
  const char* err = gather_append_cuda_launch(p, c10::cuda::getCurrentCUDAStream().stream());
  TORCH_CHECK(err == nullptr, "gather_append: CUDA kernel launch failed: ", err);
}
#endif

}  // namespace
}  // namespace regvggt

// FRAGMENT: Python code defines more ops in the same namespace.
TORCH_LIBRARY_FRAGMENT(regvggt, m) {
  m.def("gather_append(Tensor k, Tensor v, Tensor index, Tensor(a!) arena_k, Tensor(b!) arena_v, int start) -> ()");
}

TORCH_LIBRARY_IMPL(regvggt, CPU, m) { m.impl("gather_append", &regvggt::gather_append_cpu); }

#ifdef REGVGGT_WITH_CUDA
TORCH_LIBRARY_IMPL(regvggt, CUDA, m) { m.impl("gather_append", &regvggt::gather_append_cuda); }
#endif
