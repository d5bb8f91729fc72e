/* Depth rendering of the static world by per-pixel ray tests over projected triangles.
 *
 * For each triangle the pixels its projection can cover (its bounding box, after clipping the
 * triangle to the space in front of the camera) are tested with the ray through each pixel
 * centre, as a ray caster does: the ray meets the triangle when the three triple products of
 * the ray with the triangle's edge planes through the camera agree in sign, at the distance
 * where it meets the triangle's plane. The nearest hit per pixel wins. The result is what
 * casting one ray per pixel gives (sim_bridge/camera.py's open3d path, in float32 there), at a
 * small fraction of the cost on one core: most of the world lies outside the view and is
 * rejected per triangle.
 *
 * Coordinates: camera frame x right, y down, z forward (OpenCV); pixel (col, row) of the full
 * image has its centre at u = col + 0.5, v = row + 0.5.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define NEAR 1e-4

typedef struct {
    double x, y, z;
} V3;

static V3 sub(V3 a, V3 b) { return (V3){a.x - b.x, a.y - b.y, a.z - b.z}; }
static V3 cross(V3 a, V3 b) {
    return (V3){a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
static double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/* Clip polygon p (n vertices) to z >= NEAR; returns the new count (<= n + 1). */
static int clip_near(const V3 *p, int n, V3 *out) {
    int m = 0;
    for (int i = 0; i < n; i++) {
        V3 a = p[i], b = p[(i + 1) % n];
        int ain = a.z >= NEAR, bin = b.z >= NEAR;
        if (ain) out[m++] = a;
        if (ain != bin) {
            double s = (NEAR - a.z) / (b.z - a.z);
            out[m++] = (V3){a.x + (b.x - a.x) * s, a.y + (b.y - a.y) * s, NEAR};
        }
    }
    return m;
}

/* rasterize(vertices, triangles, r_wc, t, fx, fy, cx, cy, top, left, height, width,
 *           depth_out, tri_out, groups)
 *   groups: float64 (G, 6) rows (first triangle, triangle count, centre n e d, radius): the
 *   triangles of a group lie within its sphere, and a group whose sphere is outside the view
 *   is skipped whole (may be empty: every triangle tested);
 *   vertices: float64 (Nv, 3) world NED; triangles: int32 (Nt, 3);
 *   r_wc: 9 floats, world-from-camera rotation row-major; t: camera position (3 floats);
 *   depth_out: float32 (height * width), the range along each pixel's ray (inf: no hit);
 *   tri_out: int32 (height * width), the triangle hit (-1: none). */
static PyObject *rasterize(PyObject *module, PyObject *args) {
    Py_buffer vb, tb, db, ob, gb;
    double r[9], t[3], fx, fy, cx, cy;
    int top, left, h, w;
    if (!PyArg_ParseTuple(args, "y*y*(ddddddddd)(ddd)ddddiiiiw*w*y*", &vb, &tb, &r[0], &r[1],
                          &r[2], &r[3], &r[4], &r[5], &r[6], &r[7], &r[8], &t[0], &t[1], &t[2],
                          &fx, &fy, &cx, &cy, &top, &left, &h, &w, &db, &ob, &gb))
        return NULL;
    PyObject *result = NULL;
    V3 *cam = NULL;
    double *xs = NULL, *ys = NULL, *pu = NULL, *pv = NULL;
    Py_ssize_t nv = vb.len / (Py_ssize_t)(3 * sizeof(double));
    Py_ssize_t nt = tb.len / (Py_ssize_t)(3 * sizeof(int));
    Py_ssize_t ng = gb.len / (Py_ssize_t)(6 * sizeof(double));
    if (gb.len != ng * 6 * (Py_ssize_t)sizeof(double) ||
        vb.len != nv * 3 * (Py_ssize_t)sizeof(double) ||
        tb.len != nt * 3 * (Py_ssize_t)sizeof(int) || h < 1 || w < 1 ||
        db.len != (Py_ssize_t)h * w * (Py_ssize_t)sizeof(float) ||
        ob.len != (Py_ssize_t)h * w * (Py_ssize_t)sizeof(int) || !(fx > 0.0) || !(fy > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "rasterize: buffer sizes do not match");
        goto done;
    }
    const double *vin = (const double *)vb.buf;
    const int *tri = (const int *)tb.buf;
    float *depth = (float *)db.buf;
    int *hit = (int *)ob.buf;
    cam = PyMem_Malloc(sizeof(V3) * (size_t)(nv > 0 ? nv : 1));
    pu = PyMem_Malloc(sizeof(double) * (size_t)(nv > 0 ? nv : 1));
    pv = PyMem_Malloc(sizeof(double) * (size_t)(nv > 0 ? nv : 1));
    xs = PyMem_Malloc(sizeof(double) * (size_t)w);
    ys = PyMem_Malloc(sizeof(double) * (size_t)h);
    if (cam == NULL || xs == NULL || ys == NULL || pu == NULL || pv == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < nv; i++) {
        double dx = vin[3 * i] - t[0], dy = vin[3 * i + 1] - t[1], dz = vin[3 * i + 2] - t[2];
        cam[i] = (V3){r[0] * dx + r[3] * dy + r[6] * dz, r[1] * dx + r[4] * dy + r[7] * dz,
                      r[2] * dx + r[5] * dy + r[8] * dz};
        if (cam[i].z >= NEAR) {
            pu[i] = fx * cam[i].x / cam[i].z + cx;
            pv[i] = fy * cam[i].y / cam[i].z + cy;
        }
    }
    for (int c = 0; c < w; c++) xs[c] = (left + c + 0.5 - cx) / fx;
    for (int k = 0; k < h; k++) ys[k] = (top + k + 0.5 - cy) / fy;
    for (Py_ssize_t i = 0; i < (Py_ssize_t)h * w; i++) {
        depth[i] = INFINITY;
        hit[i] = -1;
    }
    int finite = isfinite(fx) && isfinite(fy) && isfinite(cx) && isfinite(cy);
    for (int i = 0; i < 9; i++) finite = finite && isfinite(r[i]);
    for (int i = 0; i < 3; i++) finite = finite && isfinite(t[i]);
    if (!finite) nt = ng = 0; /* a non-finite pose sees nothing */
    /* The view frustum of the window: x / z within [x0, x1], y / z within [y0, y1]. */
    double x0 = (left - cx) / fx, x1 = (left + w - cx) / fx;
    double y0 = (top - cy) / fy, y1 = (top + h - cy) / fy;
    /* Unit normals of the four side planes (through the camera; outside: n . p > 0). */
    double nx1 = 1.0 / sqrt(1.0 + x1 * x1), nx0 = 1.0 / sqrt(1.0 + x0 * x0);
    double ny1 = 1.0 / sqrt(1.0 + y1 * y1), ny0 = 1.0 / sqrt(1.0 + y0 * y0);
    const double *grp = (const double *)gb.buf;
    for (Py_ssize_t gi = 0; gi < (ng > 0 ? ng : 1); gi++) {
      Py_ssize_t first = 0, count = nt;
      if (ng > 0) { /* a group whose bounding sphere is outside the view is skipped whole */
        const double *g = grp + 6 * gi;
        if (!(g[0] >= 0.0 && g[1] >= 0.0 && g[0] + g[1] <= (double)nt)) {
            PyErr_SetString(PyExc_ValueError, "rasterize: a group outside the triangles");
            goto done;
        }
        first = (Py_ssize_t)g[0];
        count = (Py_ssize_t)g[1];
        double dx = g[2] - t[0], dy = g[3] - t[1], dz = g[4] - t[2], rad = g[5];
        double gx = r[0] * dx + r[3] * dy + r[6] * dz, gy = r[1] * dx + r[4] * dy + r[7] * dz;
        double gz = r[2] * dx + r[5] * dy + r[8] * dz;
        if (gz + rad < NEAR || (gx - x1 * gz) * nx1 > rad || (x0 * gz - gx) * nx0 > rad ||
            (gy - y1 * gz) * ny1 > rad || (y0 * gz - gy) * ny0 > rad)
            continue;
      }
      for (Py_ssize_t k = first; k < first + count; k++) {
        int ia = tri[3 * k], ib = tri[3 * k + 1], ic = tri[3 * k + 2];
        if (ia < 0 || ib < 0 || ic < 0 || ia >= nv || ib >= nv || ic >= nv) {
            PyErr_SetString(PyExc_ValueError, "rasterize: triangle index out of range");
            goto done;
        }
        V3 a = cam[ia], b = cam[ib], c = cam[ic];
        if (a.z < NEAR && b.z < NEAR && c.z < NEAR) continue;
        if (a.x > x1 * a.z && b.x > x1 * b.z && c.x > x1 * c.z) continue;
        if (a.x < x0 * a.z && b.x < x0 * b.z && c.x < x0 * c.z) continue;
        if (a.y > y1 * a.z && b.y > y1 * b.z && c.y > y1 * c.z) continue;
        if (a.y < y0 * a.z && b.y < y0 * b.z && c.y < y0 * c.z) continue;
        double umin = INFINITY, umax = -INFINITY, vmin = INFINITY, vmax = -INFINITY;
        if (a.z >= NEAR && b.z >= NEAR && c.z >= NEAR) {
            /* In front of the camera: the corners' projections, computed once per vertex. */
            const int idx[3] = {ia, ib, ic};
            for (int j = 0; j < 3; j++) {
                double u = pu[idx[j]], v = pv[idx[j]];
                umin = u < umin ? u : umin;
                umax = u > umax ? u : umax;
                vmin = v < vmin ? v : vmin;
                vmax = v > vmax ? v : vmax;
            }
        } else {
            V3 poly[3] = {a, b, c}, clipped[4];
            int m = clip_near(poly, 3, clipped);
            if (m < 3) continue;
            for (int j = 0; j < m; j++) {
                double u = fx * clipped[j].x / clipped[j].z + cx;
                double v = fy * clipped[j].y / clipped[j].z + cy;
                umin = u < umin ? u : umin;
                umax = u > umax ? u : umax;
                vmin = v < vmin ? v : vmin;
                vmax = v > vmax ? v : vmax;
            }
        }
        if (!(umin <= umax) || !(vmin <= vmax)) continue; /* NaN: nothing to draw */
        /* Pixel centres col + 0.5 within [umin, umax], inside the window: clamped in double
         * (the projection of a vertex just in front of the camera can be huge) before the
         * casts to int. */
        double cl = fmax(ceil(umin - 0.5), (double)left);
        double ch = fmin(floor(umax - 0.5), (double)(left + w - 1));
        double rl = fmax(ceil(vmin - 0.5), (double)top);
        double rh = fmin(floor(vmax - 0.5), (double)(top + h - 1));
        if (!(cl <= ch) || !(rl <= rh)) continue;
        int c0 = (int)cl, c1 = (int)ch, r0 = (int)rl, r1 = (int)rh;
        /* Edge planes through the camera and the triangle's plane. */
        V3 eab = cross(a, b), ebc = cross(b, c), eca = cross(c, a);
        V3 n = cross(sub(b, a), sub(c, a));
        double d = dot(n, a);
        if (d == 0.0) continue; /* the camera lies in the triangle's plane: seen edge-on */
        for (int row = r0; row <= r1; row++) {
            double yn = ys[row - top];
            /* Parts of the products constant along the row. */
            double ab0 = eab.y * yn + eab.z, bc0 = ebc.y * yn + ebc.z, ca0 = eca.y * yn + eca.z;
            double nr0 = n.y * yn + n.z;
            int base = (row - top) * w - left;
            for (int col = c0; col <= c1; col++) {
                double xn = xs[col - left];
                double s0 = eab.x * xn + ab0, s1 = ebc.x * xn + bc0, s2 = eca.x * xn + ca0;
                if (!((s0 >= 0.0 && s1 >= 0.0 && s2 >= 0.0) ||
                      (s0 <= 0.0 && s1 <= 0.0 && s2 <= 0.0)))
                    continue;
                double nr = n.x * xn + nr0;
                if (nr == 0.0) continue;
                double s = d / nr; /* the hit is s * (xn, yn, 1) */
                if (!(s > 0.0)) continue;
                float range = (float)(s * sqrt(xn * xn + yn * yn + 1.0));
                int p = base + col;
                if (range < depth[p]) {
                    depth[p] = range;
                    hit[p] = (int)k;
                }
            }
        }
    }
    }
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_Free(cam);
    PyMem_Free(pu);
    PyMem_Free(pv);
    PyMem_Free(xs);
    PyMem_Free(ys);
    PyBuffer_Release(&vb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&db);
    PyBuffer_Release(&ob);
    PyBuffer_Release(&gb);
    return result;
}

/* box_distance(lo, hi, points, out): for each point (float64 (N, 3)) the distance to the
 * nearest of the axis-aligned boxes lo[i]..hi[i] (float64 (B, 3) each), 0 inside one, inf
 * with none, into out (float64 (N,)). */
static PyObject *box_distance(PyObject *module, PyObject *args) {
    Py_buffer lb, hb, pb, ob;
    if (!PyArg_ParseTuple(args, "y*y*y*w*", &lb, &hb, &pb, &ob)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t nb = lb.len / (Py_ssize_t)(3 * sizeof(double));
    Py_ssize_t np_ = pb.len / (Py_ssize_t)(3 * sizeof(double));
    if (lb.len != hb.len || lb.len != nb * 3 * (Py_ssize_t)sizeof(double) ||
        pb.len != np_ * 3 * (Py_ssize_t)sizeof(double) ||
        ob.len != np_ * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "box_distance: buffer sizes do not match");
        goto done;
    }
    const double *lo = (const double *)lb.buf, *hi = (const double *)hb.buf;
    const double *p = (const double *)pb.buf;
    double *out = (double *)ob.buf;
    for (Py_ssize_t i = 0; i < np_; i++) {
        double best = INFINITY;
        for (Py_ssize_t b = 0; b < nb; b++) {
            double d2 = 0.0;
            for (int a = 0; a < 3; a++) {
                double x = p[3 * i + a], g = lo[3 * b + a] - x;
                if (g < x - hi[3 * b + a]) g = x - hi[3 * b + a];
                if (g > 0.0) d2 += g * g;
            }
            if (d2 < best) best = d2;
        }
        out[i] = sqrt(best);
    }
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&lb);
    PyBuffer_Release(&hb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&ob);
    return result;
}

static PyMethodDef module_methods[] = {
    {"box_distance", box_distance, METH_VARARGS,
     "box_distance(lo, hi, points, out): distance of each point to the nearest box"},
    {"rasterize", rasterize, METH_VARARGS,
     "rasterize(vertices, triangles, r_wc, t, fx, fy, cx, cy, top, left, height, width, "
     "depth_out, tri_out): nearest triangle and range along each pixel's ray"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_raster", "Depth rendering of triangle meshes, compiled.", -1,
    module_methods,
};

PyMODINIT_FUNC PyInit__raster(void) { return PyModule_Create(&module_def); }
