"""Float64 numpy transcription of RVO2's linear programs, used only as a test oracle.

It solves the LP over the ORCA lines that RVO2 itself built (read back through ``pyrvo``), so a
disagreement between RVO2 and this oracle isolates RVO2's float32 rounding from our port.
"""

import numpy as np

EPS = 1e-5


def det(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _lp1(lines, no, radius, opt, direction_opt):
    p, d = lines[no]
    dot = p @ d
    disc = dot**2 + radius**2 - p @ p
    if disc < 0:
        return None
    sd = np.sqrt(disc)
    t_left, t_right = -dot - sd, -dot + sd
    for i in range(no):
        pi, di = lines[i]
        den = det(d, di)
        num = det(di, p - pi)
        if abs(den) <= EPS:
            if num < 0:
                return None
            continue
        t = num / den
        if den >= 0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        return p + (t_right if opt @ d > 0 else t_left) * d
    return p + np.clip(d @ (opt - p), t_left, t_right) * d


def _lp2(lines, radius, opt, direction_opt):
    if direction_opt:
        result = opt * radius
    elif opt @ opt > radius**2:
        result = opt / np.sqrt(opt @ opt) * radius
    else:
        result = opt.copy()
    for i, (p, d) in enumerate(lines):
        if det(d, p - result) > 0:
            candidate = _lp1(lines, i, radius, opt, direction_opt)
            if candidate is None:
                return i, result
            result = candidate
    return len(lines), result


def _lp3(lines, num_obstacle_lines, begin, radius, result):
    distance = 0.0
    for i in range(begin, len(lines)):
        pi, di = lines[i]
        if det(di, pi - result) > distance:
            projected = list(lines[:num_obstacle_lines])
            for j in range(num_obstacle_lines, i):
                pj, dj = lines[j]
                determinant = det(di, dj)
                if abs(determinant) <= EPS:
                    if di @ dj > 0:
                        continue
                    point = 0.5 * (pi + pj)
                else:
                    point = pi + (det(dj, pi - pj) / determinant) * di
                direction = dj - di
                projected.append((point, direction / np.sqrt(direction @ direction)))
            fail, candidate = _lp2(projected, radius, np.array([-di[1], di[0]]), True)
            if fail == len(projected):
                result = candidate
            distance = det(di, pi - result)
    return result


def solve(lines, num_obstacle_lines, max_speed, pref_velocity):
    """RVO2's ``linearProgram2`` + ``linearProgram3`` in float64 over ``[(point, direction), ...]``."""
    lines = [(np.asarray(p, np.float64), np.asarray(d, np.float64)) for p, d in lines]
    fail, result = _lp2(lines, float(max_speed), np.asarray(pref_velocity, np.float64), False)
    if fail < len(lines):
        result = _lp3(lines, num_obstacle_lines, fail, float(max_speed), result)
    return result


def max_penetration(lines, num_obstacle_lines, velocity):
    """Largest violation of the agent lines (LP3's objective) and of the obstacle lines."""
    v = np.asarray(velocity, np.float64)
    pen = [det(np.asarray(d), np.asarray(p) - v) for p, d in lines]
    obstacle = max(pen[:num_obstacle_lines], default=-np.inf)
    agent = max(pen[num_obstacle_lines:], default=-np.inf)
    return agent, obstacle
