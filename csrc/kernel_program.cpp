// Host-side fast paths of the public calls (regvggt/ops/plans.py):
//
// * call_key(*values): one bytes object holding everything a call's checks and launches depend
//   on: for each tensor its sizes, strides, dtype, device, requires_grad, exact torch.Tensor and
//   16-byte alignment, for each option its type and value -- the cheap, exact key of a call's plan.
// * KernelProgram (CUDA builds): a recorded sequence of compiled-Triton-kernel launches replayed
//   with cuLaunchKernel. Python records one call's launches (function handle, grid, block,
//   shared memory, every kernel parameter) and says which parameters are the call's tensors,
//   its integers or working memory; a later call with the same key allocates the outputs, fills
//   those parameters and launches on the current stream: no Python between the call and the GPU.
#include <Python.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>
#include <torch/csrc/Device.h>
#include <torch/csrc/Dtype.h>
#include <torch/csrc/autograd/python_variable.h>
#include <torch/extension.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <map>
#include <string>
#include <tuple>
#include <vector>

#ifdef REGVGGT_WITH_CUDA
#include <ATen/cuda/EmptyTensor.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda.h>
#include <dlfcn.h>
#endif

namespace py = pybind11;

namespace regvggt {
namespace {

void append_int(std::string& key, int64_t value) {
  key.append(reinterpret_cast<const char*>(&value), sizeof(value));
}

// Type tags of call_key's plain values: 1 vs 1.0 vs True (equal in Python) get different keys.
enum Tag : char { kNone = 0, kTensor = 1, kFalse, kTrue, kInt, kFloat, kStr, kTuple, kDtype, kDevice };

void append_tensor(std::string& key, PyObject* obj) {
  const at::Tensor& t = THPVariable_Unpack(obj);
  bool aligned = false;
  try {
    aligned = t.has_storage() && (reinterpret_cast<uintptr_t>(t.const_data_ptr()) & 15) == 0;
  } catch (const c10::Error&) {  // no data (e.g. meta tensors): never launched natively
  }
  const bool exact = Py_TYPE(obj) == reinterpret_cast<PyTypeObject*>(THPVariableClass);  // not Parameter
  key.push_back(kTensor);
  key.push_back(static_cast<char>(exact | t.requires_grad() << 1 | aligned << 2 | t.is_neg() << 3 |
                                  t.is_conj() << 4));
  key.push_back(static_cast<char>(t.scalar_type()));
  key.push_back(static_cast<char>(t.device().type()));
  key.push_back(static_cast<char>(t.device().index()));
  key.push_back(static_cast<char>(t.dim()));
  for (int64_t s : t.sizes()) append_int(key, s);
  for (int64_t s : t.strides()) append_int(key, s);
}

// Appends one value; false for one it cannot encode exactly (another type, an int past 64 bits).
// The plain types go first: THPVariable_Check is an isinstance() walk for anything but a tensor.
bool append_value(std::string& key, PyObject* obj) {
  if (obj == Py_None) {
    key.push_back(kNone);
  } else if (obj == Py_True || obj == Py_False) {
    key.push_back(obj == Py_True ? kTrue : kFalse);
  } else if (PyLong_CheckExact(obj)) {
    int overflow = 0;
    const long long value = PyLong_AsLongLongAndOverflow(obj, &overflow);
    if (overflow != 0) return false;
    key.push_back(kInt);
    append_int(key, value);
  } else if (PyFloat_CheckExact(obj)) {
    const double value = PyFloat_AS_DOUBLE(obj);
    key.push_back(kFloat);
    key.append(reinterpret_cast<const char*>(&value), sizeof(value));
  } else if (PyUnicode_CheckExact(obj)) {
    Py_ssize_t size = 0;
    const char* text = PyUnicode_AsUTF8AndSize(obj, &size);
    if (text == nullptr) {
      PyErr_Clear();
      return false;
    }
    key.push_back(kStr);
    append_int(key, size);
    key.append(text, size);
  } else if (PyTuple_CheckExact(obj)) {
    key.push_back(kTuple);
    append_int(key, PyTuple_GET_SIZE(obj));
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(obj); ++i) {
      if (!append_value(key, PyTuple_GET_ITEM(obj, i))) return false;
    }
  } else if (THPDtype_Check(obj)) {
    key.push_back(kDtype);
    key.push_back(static_cast<char>(reinterpret_cast<THPDtype*>(obj)->scalar_type));
  } else if (THPDevice_Check(obj)) {
    const c10::Device& device = reinterpret_cast<THPDevice*>(obj)->device;
    key.push_back(kDevice);
    key.push_back(static_cast<char>(device.type()));
    key.push_back(static_cast<char>(device.index()));
  } else if (THPVariable_Check(obj)) {
    append_tensor(key, obj);
  } else {
    return false;
  }
  return true;
}

// The values of a call -> one bytes object: a tensor's flags, dtype, device, ndim, sizes and strides
// (not its values), a plain value's type and value. TypeError for any other value (the caller's
// checks then say what is wrong with it, or it goes without a plan).
py::bytes call_key(const py::args& args) {
  std::string key;
  key.reserve(args.size() * 48);
  for (const auto& arg : args) {
    if (!append_value(key, arg.ptr())) {
      throw py::type_error("call_key takes tensors, None, bool, int, float, str, torch.dtype, torch.device "
                           "and tuples of them");
    }
  }
  return py::bytes(key);
}

#ifdef REGVGGT_WITH_CUDA

using LaunchKernelFn = decltype(&cuLaunchKernel);
using GetErrorStringFn = decltype(&cuGetErrorString);

struct Driver {
  LaunchKernelFn launch = nullptr;
  GetErrorStringFn error_string = nullptr;
};

// The driver API from libcuda itself, as Triton's launcher loads it (the extension links the runtime only).
const Driver& driver() {
  static const Driver loaded = [] {
    Driver d;
    void* lib = dlopen("libcuda.so.1", RTLD_NOW | RTLD_GLOBAL);
    if (lib != nullptr) {
      d.launch = reinterpret_cast<LaunchKernelFn>(dlsym(lib, "cuLaunchKernel"));
      d.error_string = reinterpret_cast<GetErrorStringFn>(dlsym(lib, "cuGetErrorString"));
    }
    return d;
  }();
  TORCH_CHECK(loaded.launch != nullptr, "regvggt: cuLaunchKernel not found in libcuda.so.1");
  return loaded;
}

constexpr size_t kMaxParams = 128;

// Working memory of the launches (split partials, kernel 2's saliency row, atomic tickets), one buffer
// per (device, stream, slot) shared by every program, as kernels/_common.py shares its own: launches
// ordered on one stream never overlap. Zeroed slots hold tickets, which every kernel re-zeroes after
// use. Only touched with the GIL held (from KernelProgram::run).
void* scratch_pointer(int device, CUstream stream, int slot, int64_t nbytes, bool zeroed) {
  static std::map<std::tuple<int, uintptr_t, int>, at::Tensor> buffers;
  at::Tensor& buffer = buffers[{device, reinterpret_cast<uintptr_t>(stream), slot}];
  if (!buffer.defined() || buffer.numel() < nbytes) {
    const auto options = at::TensorOptions().dtype(at::kByte).device(at::kCUDA, device);
    const int64_t size = std::max<int64_t>(nbytes, 1024);
    buffer = zeroed ? at::zeros({size}, options) : at::empty({size}, options);
  }
  return buffer.data_ptr();
}

struct Launch {
  CUfunction function;
  unsigned grid[3];
  unsigned threads;
  unsigned shared_bytes;
  std::vector<uint64_t> cells;                           // one 8-byte cell per kernel parameter, scalars filled in
  std::vector<std::pair<int, int>> pointers;             // (parameter, slot): the slot's data pointer
  std::vector<std::tuple<int, int, bool>> integers;      // (parameter, integer argument, 64-bit)
  std::vector<std::tuple<int, int, int64_t, bool>> scratch;  // (parameter, slot, bytes, zeroed)
};

class KernelProgram {
 public:
  // examples: tensors shaped and typed like the outputs (allocated contiguous per call)
  KernelProgram(int64_t num_inputs, int64_t num_integers, const std::vector<at::Tensor>& examples)
      : num_inputs_(num_inputs), num_integers_(num_integers) {
    TORCH_CHECK(!examples.empty(), "a program returns at least one output");
    device_ = examples[0].device();
    TORCH_CHECK(device_.is_cuda(), "KernelProgram outputs live on a CUDA device");
    TORCH_CHECK(num_inputs >= 0 && num_integers >= 0 &&
                    num_inputs + static_cast<int64_t>(examples.size()) <= static_cast<int64_t>(kMaxParams) &&
                    num_integers <= static_cast<int64_t>(kMaxParams),
                "KernelProgram takes at most ", kMaxParams, " tensors and ", kMaxParams, " integers");
    for (const auto& e : examples) {
      outputs_.emplace_back(e.sizes().vec(), e.scalar_type());
    }
  }

  void add_launch(uint64_t function, std::tuple<unsigned, unsigned, unsigned> grid, unsigned threads,
                  unsigned shared_bytes, std::vector<uint64_t> cells, std::vector<std::pair<int, int>> pointers,
                  std::vector<std::tuple<int, int, bool>> integers,
                  std::vector<std::tuple<int, int, int64_t, bool>> scratch) {
    TORCH_CHECK(cells.size() <= kMaxParams, "too many kernel parameters: ", cells.size());
    const int slots = static_cast<int>(num_inputs_ + outputs_.size());
    for (const auto& p : pointers) {
      TORCH_CHECK(p.first >= 0 && p.first < static_cast<int>(cells.size()) && p.second >= 0 && p.second < slots,
                  "pointer parameter out of range");
    }
    for (const auto& i : integers) {
      TORCH_CHECK(std::get<0>(i) >= 0 && std::get<0>(i) < static_cast<int>(cells.size()) && std::get<1>(i) >= 0 &&
                      std::get<1>(i) < num_integers_,
                  "integer parameter out of range");
    }
    for (const auto& w : scratch) {
      TORCH_CHECK(std::get<0>(w) >= 0 && std::get<0>(w) < static_cast<int>(cells.size()) && std::get<2>(w) >= 0,
                  "scratch parameter out of range");
    }
    launches_.push_back(Launch{reinterpret_cast<CUfunction>(function),
                               {std::get<0>(grid), std::get<1>(grid), std::get<2>(grid)},
                               threads,
                               shared_bytes,
                               std::move(cells),
                               std::move(pointers),
                               std::move(integers),
                               std::move(scratch)});
  }

  // (*inputs, *integers) -> tuple of the outputs. The caller's plan key guarantees the inputs'
  // shapes, strides, dtypes, device and alignment; the pointers are read here.
  py::tuple run(const py::args& args) const {
    TORCH_CHECK(static_cast<int64_t>(args.size()) == num_inputs_ + num_integers_, "KernelProgram takes ",
                num_inputs_, " tensors and ", num_integers_, " integers, got ", args.size(), " arguments");
    void* slots[kMaxParams];  // inputs, then outputs: bounded by the constructor
    for (int64_t i = 0; i < num_inputs_; ++i) {
      PyObject* obj = args[i].ptr();
      if (obj == Py_None) {
        slots[i] = nullptr;
      } else {
        TORCH_CHECK_TYPE(THPVariable_Check(obj), "KernelProgram input ", i, " must be a tensor or None");
        slots[i] = THPVariable_Unpack(obj).data_ptr();
      }
    }
    int64_t integers[kMaxParams];
    for (int64_t i = 0; i < num_integers_; ++i) {
      integers[i] = args[num_inputs_ + i].cast<int64_t>();
    }
    c10::cuda::CUDAGuard guard(device_);
    py::tuple result(outputs_.size());
    std::vector<at::Tensor> outs;
    outs.reserve(outputs_.size());
    for (size_t o = 0; o < outputs_.size(); ++o) {
      // the caching allocator directly: at::empty's dispatch costs as much again on the host
      outs.emplace_back(at::detail::empty_cuda(outputs_[o].first, outputs_[o].second, device_, std::nullopt));
      slots[num_inputs_ + o] = outs.back().data_ptr();
    }
    const CUstream stream = c10::cuda::getCurrentCUDAStream(device_.index()).stream();
    const Driver& cu = driver();
    for (const Launch& l : launches_) {
      uint64_t cells[kMaxParams];
      void* params[kMaxParams];
      std::memcpy(cells, l.cells.data(), l.cells.size() * sizeof(uint64_t));
      for (const auto& p : l.pointers) {
        cells[p.first] = reinterpret_cast<uint64_t>(slots[p.second]);
      }
      for (const auto& [param, slot, nbytes, zeroed] : l.scratch) {
        cells[param] = reinterpret_cast<uint64_t>(scratch_pointer(device_.index(), stream, slot, nbytes, zeroed));
      }
      for (const auto& [param, index, wide] : l.integers) {
        const int64_t value = integers[index];
        if (wide) {
          std::memcpy(&cells[param], &value, sizeof(int64_t));
        } else {
          TORCH_CHECK(value >= INT32_MIN && value <= INT32_MAX, "integer argument ", index, " = ", value,
                      " does not fit the kernel's int32 parameter");
          const int32_t narrow = static_cast<int32_t>(value);
          std::memcpy(&cells[param], &narrow, sizeof(int32_t));
        }
      }
      for (size_t i = 0; i < l.cells.size(); ++i) {
        params[i] = &cells[i];
      }
      const CUresult status = cu.launch(l.function, l.grid[0], l.grid[1], l.grid[2], l.threads, 1, 1,
                                        l.shared_bytes, stream, params, nullptr);
      if (status != CUDA_SUCCESS) {
        const char* message = nullptr;
        if (cu.error_string != nullptr) cu.error_string(status, &message);
        TORCH_CHECK(false, "regvggt: cuLaunchKernel failed: ", message ? message : "unknown error", " (",
                    static_cast<int>(status), ")");
      }
    }
    for (size_t o = 0; o < outs.size(); ++o) {
      result[o] = py::reinterpret_steal<py::object>(THPVariable_Wrap(std::move(outs[o])));
    }
    return result;
  }

 private:
  int64_t num_inputs_;
  int64_t num_integers_;
  c10::Device device_{c10::kCUDA};
  std::vector<std::pair<std::vector<int64_t>, at::ScalarType>> outputs_;
  std::vector<Launch> launches_;
};

#endif  // REGVGGT_WITH_CUDA

}  // namespace

void register_kernel_program(py::module& m) {
  m.def("call_key", &call_key,
        "(*values) -> bytes: of each tensor its sizes, strides, dtype, device, requires_grad, exact type and "
        "16-byte alignment, of each None, bool, int, float, str, dtype, device or tuple its type and value: "
        "the lookup key of a call's plan");
#ifdef REGVGGT_WITH_CUDA
  py::class_<KernelProgram>(m, "KernelProgram",
                            "recorded compiled-Triton-kernel launches, replayed with cuLaunchKernel")
      .def(py::init<int64_t, int64_t, const std::vector<at::Tensor>&>(), py::arg("num_inputs"),
           py::arg("num_integers"), py::arg("examples"))
      .def("add_launch", &KernelProgram::add_launch, py::arg("function"), py::arg("grid"), py::arg("threads"),
           py::arg("shared_bytes"), py::arg("cells"), py::arg("pointers"), py::arg("integers"), py::arg("scratch"))
      .def("__call__", &KernelProgram::run);
#endif
}

}  // namespace regvggt
