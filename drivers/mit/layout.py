"""The MIT actuator protocol's frame layouts, once, compiled (numba): the command frame (position
16 bits, velocity 12, kp 12, kd 12, feed-forward torque 12) and the 6-byte reply (motor id,
position 16, velocity 12, torque 12), both big-endian bit packing as the Mini Cheetah actuator's
firmware defines them, and the fixed-point conversion of each field over its range.

A field's integer is u = (x - x_min) / step with x clamped to the range and
step = (x_max - x_min) / (2^bits - 1); its value back is u * step + x_min, as a DBC tool computes
it with the step as factor and x_min as offset. The actuator's firmware truncates u toward zero; a host that does the same commands up to one step less torque
than asked (zero torque of a +-18 N·m range becomes -8.8 mN·m), so the host rounds to the nearest
integer (at most half a step off) and the emulated actuator truncates, as the real one does.

Frames travel here as integers: the command's 8 bytes as one big-endian uint64 would not fit
numba's int64, so it is split in its high 4 and low 4 bytes; the reply's 6 bytes fit in one.
codec.py wraps these with checks and bytes; the DBC (codec.dbc_text) describes the same layout.
"""

from __future__ import annotations

from numba import njit

POSITION_BITS = 16
VELOCITY_BITS = 12
KP_BITS = 12
KD_BITS = 12
TORQUE_BITS = 12


@njit(cache=True)
def field_step(x_min, x_max, bits):
    """One integer step of a field: (x_max - x_min) / (2^bits - 1) (the DBC's factor)."""
    return (x_max - x_min) / ((1 << bits) - 1)


@njit(cache=True)
def to_uint(x, x_min, x_max, bits, nearest):
    """The field integer of a finite x over [x_min, x_max]: clamped, then rounded to the nearest
    integer, ties to even (nearest: the host; a DBC tool encodes so too) or truncated (the firmware)."""
    if x < x_min:
        x = x_min
    elif x > x_max:
        x = x_max
    top = (1 << bits) - 1
    scaled = (x - x_min) / field_step(x_min, x_max, bits)
    u = round(scaled) if nearest else int(scaled)
    return max(0, min(u, top))


@njit(cache=True)
def to_float(u, x_min, x_max, bits):
    """The value of a field integer: u * step + x_min (how a DBC tool decodes it)."""
    return u * field_step(x_min, x_max, bits) + x_min


@njit(cache=True)
def pack_command(p_int, v_int, kp_int, kd_int, t_int):
    """The command's bytes b0..b7 as (b0..b3, b4..b7), each a big-endian uint32:
    b0 = p >> 8, b1 = p & 0xFF, b2 = v >> 4, b3 = (v & 0xF) << 4 | kp >> 8, b4 = kp & 0xFF,
    b5 = kd >> 4, b6 = (kd & 0xF) << 4 | t >> 8, b7 = t & 0xFF."""
    high = (p_int << 16) | ((v_int >> 4) << 8) | (((v_int & 0xF) << 4) | (kp_int >> 8))
    low = ((kp_int & 0xFF) << 24) | ((kd_int >> 4) << 16) | ((((kd_int & 0xF) << 4) | (t_int >> 8)) << 8) | (t_int & 0xFF)
    return high, low


@njit(cache=True)
def unpack_command(high, low):
    """(p, v, kp, kd, t) field integers of a command's (b0..b3, b4..b7)."""
    p_int = high >> 16
    v_int = ((high >> 8) & 0xFF) << 4 | ((high >> 4) & 0xF)
    kp_int = (high & 0xF) << 8 | (low >> 24)
    kd_int = ((low >> 16) & 0xFF) << 4 | ((low >> 12) & 0xF)
    t_int = ((low >> 8) & 0xF) << 8 | (low & 0xFF)
    return p_int, v_int, kp_int, kd_int, t_int


@njit(cache=True)
def pack_reply(motor_id, p_int, v_int, t_int):
    """The reply's 6 bytes as one big-endian integer: b0 = id, b1 = p >> 8, b2 = p & 0xFF,
    b3 = v >> 4, b4 = (v & 0xF) << 4 | t >> 8, b5 = t & 0xFF."""
    return (motor_id << 40) | (p_int << 24) | ((v_int >> 4) << 16) | ((((v_int & 0xF) << 4) | (t_int >> 8)) << 8) | (t_int & 0xFF)


@njit(cache=True)
def unpack_reply(word):
    """(motor id, p, v, t) field integers of a reply's 6 bytes (a big-endian integer)."""
    motor_id = word >> 40
    p_int = (word >> 24) & 0xFFFF
    v_int = ((word >> 16) & 0xFF) << 4 | ((word >> 12) & 0xF)
    t_int = ((word >> 8) & 0xF) << 8 | (word & 0xFF)
    return motor_id, p_int, v_int, t_int


@njit(cache=True)
def reply_word(motor_id, position_rad, velocity_rad_s, torque_nm, p_min, p_max, v_min, v_max, t_min, t_max):
    """The reply of an actuator in one call (its 6 bytes as pack_reply gives them), each field
    truncated as the firmware does: what codec.encode_reply computes without its checks, for the
    emulated actuators' every cycle."""
    return pack_reply(motor_id, to_uint(position_rad, p_min, p_max, POSITION_BITS, False),
                      to_uint(velocity_rad_s, v_min, v_max, VELOCITY_BITS, False),
                      to_uint(torque_nm, t_min, t_max, TORQUE_BITS, False))
