// Build facts only nvcc knows: __CUDA_ARCH_LIST__ lists the virtual architectures of this
// compilation (e.g. 800,900), the same for every .cu file of the extension.
#include <string>

#define REGVGGT_STR_(...) #__VA_ARGS__
#define REGVGGT_STR(...) REGVGGT_STR_(__VA_ARGS__)

std::string cuda_arch_list() {
#ifdef __CUDA_ARCH_LIST__
  return REGVGGT_STR(__CUDA_ARCH_LIST__);
#else
  return "";
#endif
}
