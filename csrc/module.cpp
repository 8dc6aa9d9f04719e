// The Python module regvggt._C. Importing it runs the TORCH_LIBRARY registrations
// of every op in csrc/ (torch.ops.regvggt.*); the module itself only reports how
// it was built, so that `regvggt info` can say why a wheel does not fit the torch or GPU it runs on, and
// holds the host-side fast paths of the public calls (kernel_program.cpp).
#include <pybind11/pybind11.h>
#include <torch/version.h>

#include <string>

namespace regvggt {
void register_kernel_program(pybind11::module& m);  // kernel_program.cpp: call_key, KernelProgram
}

#ifdef REGVGGT_WITH_CUDA
std::string cuda_arch_list();  // module_cuda.cu: the compute capabilities nvcc compiled for
#endif

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "regvggt C++/CUDA ops, registered as torch.ops.regvggt.*";
  regvggt::register_kernel_program(m);
  m.def("has_cuda", [] {
#ifdef REGVGGT_WITH_CUDA
    return true;
#else
    return false;
#endif
  }, "whether the CUDA kernels were compiled in");
  m.def("cuda_archs", [] {
#ifdef REGVGGT_WITH_CUDA
    return cuda_arch_list();
#else
    return std::string();
#endif
  }, "compute capabilities the CUDA kernels were compiled for, e.g. '800,900' (empty without CUDA)");
  m.def("torch_version", [] {
    return std::to_string(TORCH_VERSION_MAJOR) + "." + std::to_string(TORCH_VERSION_MINOR) + "." +
           std::to_string(TORCH_VERSION_PATCH);
  }, "the torch version the extension was built against (its C++ ABI must match the running torch's)");
}
