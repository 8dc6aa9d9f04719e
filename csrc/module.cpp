// The Python module regvggt._C. Importing it runs the TORCH_LIBRARY registrations
// of every op in csrc/ (torch.ops.regvggt.*); the module itself only reports how
// it was built.
#include <pybind11/pybind11.h>

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "regvggt C++/CUDA ops, registered as torch.ops.regvggt.*";
  m.def("has_cuda", [] {
#ifdef REGVGGT_WITH_CUDA
    return true;
#else
    return false;
#endif
  }, "whether the CUDA kernels were compiled in");
}
