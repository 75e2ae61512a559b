"""The few ONNX messages the runtime reads and writes itself, in protobuf's wire format.

The edge install has no `onnx` package (pyproject.toml: only the training side touches onnx), and what the runtime
needs of a graph is small: find and rename a node's inputs, add a node and an initializer (kernel_forms.py), and build
a one-node probe graph (integer_kernels.py). A message is a list of (field number, wire type, value); lengths are
recomputed on encoding, so an edited message stays valid protobuf. Field numbers are onnx.proto's.
"""

from __future__ import annotations

import numpy as np

from kinrt_edge.core.errors import BundleError

VARINT, I64, LEN, I32 = 0, 1, 2, 5
Field = tuple[int, int, "int | bytes | memoryview"]

# onnx.proto field numbers
MODEL_IR_VERSION, MODEL_OPSET_IMPORT, MODEL_GRAPH = 1, 8, 7
OPSET_DOMAIN, OPSET_VERSION = 1, 2
GRAPH_NODE, GRAPH_NAME, GRAPH_INITIALIZER, GRAPH_INPUT, GRAPH_OUTPUT = 1, 2, 5, 11, 12
NODE_INPUT, NODE_OUTPUT, NODE_NAME, NODE_OP_TYPE, NODE_ATTRIBUTE, NODE_DOMAIN = 1, 2, 3, 4, 5, 7
ATTR_NAME, ATTR_I, ATTR_TYPE, ATTR_TYPE_INT = 1, 3, 20, 2
TENSOR_DIMS, TENSOR_DATA_TYPE, TENSOR_NAME, TENSOR_RAW_DATA = 1, 2, 8, 9
VALUE_NAME, VALUE_TYPE, TYPE_TENSOR, TENSOR_ELEM_TYPE, TENSOR_SHAPE, SHAPE_DIM, DIM_VALUE = 1, 2, 1, 1, 2, 1, 1
# TensorProto.DataType
FLOAT, UINT8, INT8, INT32 = 1, 2, 3, 6
DTYPES = {FLOAT: np.float32, UINT8: np.uint8, INT8: np.int8, INT32: np.int32}


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise BundleError("truncated protobuf (a varint runs past the end)")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _put_varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative int64s are ten bytes of two's complement
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def parse(buf: bytes | memoryview) -> list[Field]:
    """One message's fields in order; length-delimited values are views into ``buf`` (nothing is copied)."""
    buf = memoryview(buf)
    fields, pos = [], 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == VARINT:
            value, pos = _varint(buf, pos)
        elif wire == LEN:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        elif wire in (I64, I32):
            size = 8 if wire == I64 else 4
            value, pos = buf[pos : pos + size], pos + size
        else:
            raise BundleError(f"not an ONNX protobuf (wire type {wire} in field {number})")
        if pos > len(buf):
            raise BundleError(f"truncated protobuf (field {number} runs past the end)")
        fields.append((number, wire, value))
    return fields


def _packed(buf: memoryview) -> list[int]:
    values, pos = [], 0
    while pos < len(buf):
        value, pos = _varint(buf, pos)
        values.append(value)
    return values


def encode(fields: list[Field]) -> bytes:
    out = []
    for number, wire, value in fields:
        out.append(_put_varint(number << 3 | wire))
        if wire == VARINT:
            out.append(_put_varint(value))
        else:
            if wire == LEN:
                out.append(_put_varint(len(value)))
            out.append(bytes(value))
    return b"".join(out)


def strings(fields: list[Field], number: int) -> list[str]:
    return [bytes(v).decode() for n, _, v in fields if n == number]


def first(fields: list[Field], number: int, default=None):
    return next((v for n, _, v in fields if n == number), default)


def text(number: int, value: str) -> Field:
    return (number, LEN, value.encode())


def message(number: int, fields: list[Field]) -> Field:
    return (number, LEN, encode(fields))


def tensor(name: str, array: np.ndarray) -> Field:
    """A graph initializer (GraphProto.initializer) holding ``array`` inline."""
    elem = next(code for code, dtype in DTYPES.items() if dtype == array.dtype)
    dims = [(TENSOR_DIMS, VARINT, int(d)) for d in array.shape]
    raw = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    return message(GRAPH_INITIALIZER, [*dims, (TENSOR_DATA_TYPE, VARINT, elem), text(TENSOR_NAME, name), (TENSOR_RAW_DATA, LEN, raw)])


def tensor_array(fields: list[Field]) -> np.ndarray | None:
    """An initializer's values when they are inline raw bytes of a type in DTYPES, else None."""
    elem, raw = first(fields, TENSOR_DATA_TYPE), first(fields, TENSOR_RAW_DATA)
    if elem not in DTYPES or raw is None:
        return None
    dims = []
    for n, wire, v in fields:
        if n == TENSOR_DIMS:
            dims += [v] if wire == VARINT else _packed(v)
    return np.frombuffer(bytes(raw), np.dtype(DTYPES[elem]).newbyteorder("<")).reshape(dims)


def node(op_type: str, inputs: list[str], outputs: list[str], domain: str = "", **ints: int) -> Field:
    attrs = [
        message(NODE_ATTRIBUTE, [text(ATTR_NAME, k), (ATTR_I, VARINT, v), (ATTR_TYPE, VARINT, ATTR_TYPE_INT)]) for k, v in ints.items()
    ]
    body = [*(text(NODE_INPUT, i) for i in inputs), *(text(NODE_OUTPUT, o) for o in outputs), text(NODE_OP_TYPE, op_type), *attrs]
    return message(GRAPH_NODE, body + ([text(NODE_DOMAIN, domain)] if domain else []))


def value_info(number: int, name: str, elem: int, shape: tuple[int, ...]) -> Field:
    dims = [message(SHAPE_DIM, [(DIM_VALUE, VARINT, d)]) for d in shape]
    tensor_type = message(TYPE_TENSOR, [(TENSOR_ELEM_TYPE, VARINT, elem), message(TENSOR_SHAPE, dims)])
    return message(number, [text(VALUE_NAME, name), message(VALUE_TYPE, [tensor_type])])


def model(graph: list[Field], opsets: dict[str, int], ir_version: int = 8) -> bytes:
    imports = [message(MODEL_OPSET_IMPORT, [text(OPSET_DOMAIN, d), (OPSET_VERSION, VARINT, v)]) for d, v in opsets.items()]
    return encode([(MODEL_IR_VERSION, VARINT, ir_version), *imports, message(MODEL_GRAPH, graph)])
