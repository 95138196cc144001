"""Kernel data held by reference: how one compiled loop steps a run of like components in a loop.

The compiled time loop (``quadfleet.cosim.steploop``) unrolls one call per entry of the schedule, and
numba types each entry's kernel data by value: a structure of every array of the component. A system of
many components of one kind (the per-vehicle layout: a plant, an outer and an inner loop per follower)
would unroll into many copies of the same kernels, and LLVM's time to optimise the loop grows much
faster than the copies. A :class:`KernelRef` holds one component's kernel data behind a pointer, so a
tuple of references to components of one type is a homogeneous tuple that the loop indexes at run time:
each kind of kernel is compiled once, whatever the number of components.

Reading ``ref.data`` in compiled code borrows the structure (no reference counting), so the time loop
stays compiled without numba's runtime; the references themselves are made by :func:`make_ref`, which
numba compiles (and caches) once per kernel-data type. Only compiled code uses references: the numpy path
and the Python loop step the kernel data or the components themselves.
"""

from __future__ import annotations

from typing import Any

from quadfleet.components.kernel import COMPILED, law

#: kernel-data classes from these modules may be held by reference (their types are stored in the cache
#: index of :func:`make_ref`, which every process must be able to read back)
SHAREABLE_MODULES = ("quadfleet.components.",)

if COMPILED:
    import numba
    from numba.core import cgutils, types
    from numba.core.extending import lower_getattr
    from numba.core.runtime.nrtdynmod import _meminfo_struct_type
    from numba.experimental import structref

    @structref.register
    class KernelRefType(types.StructRef):
        """A reference to one kernel-data structure (field ``data``)."""

        def preprocess_fields(self, fields):
            return tuple((name, types.unliteral(t)) for name, t in fields)

    class KernelRef(structref.StructRefProxy):
        """A kernel-data structure behind a pointer (made by :func:`make_ref`)."""

    structref.define_proxy(KernelRef, KernelRefType, ["data"])

    # structref's own ``ref.data`` increments the reference count of every array in the structure (and
    # needs numba's runtime); this one, registered for the attribute, takes precedence over it
    @lower_getattr(KernelRefType, "data")
    def _borrow_data(context, builder, typ, value):
        """``ref.data`` without reference counting: the payload pointer of the reference's memory block
        (what numba's runtime returns for it), read as the kernel-data structure."""
        ref = cgutils.create_struct_proxy(typ)(context, builder, value=value)
        block = builder.bitcast(ref.meminfo, _meminfo_struct_type.as_pointer())
        payload = builder.load(cgutils.gep(builder, block, 0, 3))
        model = context.data_model_manager[typ.get_data_type()]
        pointer = builder.bitcast(payload, model.get_value_type().as_pointer())
        fields = cgutils.create_struct_proxy(typ.get_data_type())(context, builder, ref=pointer)
        return fields.data

    @law(allocates=True)
    def make_ref(data):
        """A reference to ``data`` (which it keeps alive)."""
        return KernelRef(data)

    def shareable(data: Any) -> bool:
        """True when components with this kernel data may be stepped through references."""
        return type(data).__module__.startswith(SHAREABLE_MODULES)

    def is_ref(numba_type) -> bool:
        """True for the numba type of a :class:`KernelRef`."""
        return isinstance(numba_type, KernelRefType)

    def referenced(numba_type):
        """The kernel-data type a reference type holds."""
        return numba_type.field_dict["data"]

    def kernel_type(data: Any):
        """The numba type of ``data`` (what decides whether two components share a compiled kernel)."""
        return numba.typeof(data)

else:

    def shareable(data: Any) -> bool:
        """Nothing is held by reference on the numpy path."""
        return False
