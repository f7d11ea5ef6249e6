// Non-owning, C-ordered views of the float64 / int64 buffers the Python side allocates: the
// compiled core's only array type. Indexing mirrors numpy: v(i, j) is an element, v[i] the
// sub-view of one leading index (the numba code's ``a[b]``).
#pragma once

#include <algorithm>
#include <cstdint>

namespace cordriver_qp {

using i64 = std::int64_t;

template <class T>
struct Vec {
    T* p = nullptr;
    i64 n = 0;
    T& operator[](i64 i) const { return p[i]; }
    T& operator()(i64 i) const { return p[i]; }
    i64 size() const { return n; }
    void fill(T v) const { std::fill(p, p + n, v); }
    void copy_from(const Vec<T>& o) const { std::copy(o.p, o.p + n, p); }
};

template <class T>
struct Mat {
    T* p = nullptr;
    i64 n0 = 0, n1 = 0;
    T& operator()(i64 i, i64 j) const { return p[i * n1 + j]; }
    Vec<T> operator[](i64 i) const { return {p + i * n1, n1}; }
    i64 rows() const { return n0; }
    i64 cols() const { return n1; }
    i64 size() const { return n0 * n1; }
    void fill(T v) const { std::fill(p, p + n0 * n1, v); }
    void copy_from(const Mat<T>& o) const { std::copy(o.p, o.p + n0 * n1, p); }
};

template <class T>
struct Ten3 {
    T* p = nullptr;
    i64 n0 = 0, n1 = 0, n2 = 0;
    T& operator()(i64 i, i64 j, i64 k) const { return p[(i * n1 + j) * n2 + k]; }
    Mat<T> operator[](i64 i) const { return {p + i * n1 * n2, n1, n2}; }
    i64 size() const { return n0 * n1 * n2; }
    void fill(T v) const { std::fill(p, p + size(), v); }
};

template <class T>
struct Ten4 {
    T* p = nullptr;
    i64 n0 = 0, n1 = 0, n2 = 0, n3 = 0;
    T& operator()(i64 i, i64 j, i64 k, i64 l) const { return p[((i * n1 + j) * n2 + k) * n3 + l]; }
    Ten3<T> operator[](i64 i) const { return {p + i * n1 * n2 * n3, n1, n2, n3}; }
    i64 size() const { return n0 * n1 * n2 * n3; }
};

using VecD = Vec<double>;
using VecI = Vec<i64>;
using MatD = Mat<double>;
using MatI = Mat<i64>;
using Ten3D = Ten3<double>;
using Ten4D = Ten4<double>;

// Carves consecutive blocks out of one buffer, in order (the layout of the numba views).
template <class T>
struct Cutter {
    T* base;
    i64 o = 0;
    Vec<T> vec(i64 n) {
        Vec<T> v{base + o, n};
        o += n;
        return v;
    }
    Mat<T> mat(i64 a, i64 b) {
        Mat<T> v{base + o, a, b};
        o += a * b;
        return v;
    }
    Ten3<T> ten3(i64 a, i64 b, i64 c) {
        Ten3<T> v{base + o, a, b, c};
        o += a * b * c;
        return v;
    }
    Ten4<T> ten4(i64 a, i64 b, i64 c, i64 d) {
        Ten4<T> v{base + o, a, b, c, d};
        o += a * b * c * d;
        return v;
    }
};

// Scratch owned by one call (the numba code's np.empty), zero-initialised on request.
template <class T>
struct Owned {
    T* data = nullptr;
    i64 n = 0;
    explicit Owned(i64 size, bool zero = false) : data(new T[size > 0 ? size : 1]), n(size) {
        if (zero) std::fill(data, data + (size > 0 ? size : 1), T(0));
    }
    Owned(const Owned&) = delete;
    Owned& operator=(const Owned&) = delete;
    ~Owned() { delete[] data; }
    Vec<T> vec() const { return {data, n}; }
    Mat<T> mat(i64 a, i64 b) const { return {data, a, b}; }
    Ten3<T> ten3(i64 a, i64 b, i64 c) const { return {data, a, b, c}; }
};

}  // namespace cordriver_qp
