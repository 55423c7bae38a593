"""Rewrite the wheel build host's include paths in the venv's rosidl CMake exports.

The ROS 2 PyPI wheels ship share/*/cmake/*__rosidl_generator_pyExport.cmake files whose
INTERFACE_INCLUDE_DIRECTORIES name folders of the machine that built the wheels
(/opt/python/cp311-cp311/include/python3.11 and
/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include). CMake then stops
at generate time ("includes non-existent path") when a package such as case_msgs links to
them. This replaces them with this venv's Python include folder and numpy include folder.

Run with the venv's python. Idempotent: files without an /opt/python/ path are left alone,
so a second run changes nothing. Prints how many files it rewrote.
"""

import glob
import os
import re
import sys
import sysconfig

import numpy

PY_INCLUDE_RE = re.compile(r'/opt/python/[^;"\s]*?/include/python3\.\d+')
NUMPY_INCLUDE_RE = re.compile(r'/opt/python/[^;"\s]*?/site-packages/numpy/(?:_core|core)/include')


def main() -> int:
    py_include = sysconfig.get_paths()['include']
    np_include = numpy.get_include()
    for path in (py_include, np_include):
        if not os.path.isdir(path):
            print(f'fix_rosidl_cmake: include folder {path} does not exist', file=sys.stderr)
            return 1
    pattern = os.path.join(sys.prefix, 'share', '*', 'cmake', '*__rosidl_generator_pyExport.cmake')
    changed = 0
    leftovers = []
    for cmake_file in sorted(glob.glob(pattern)):
        with open(cmake_file, encoding='utf-8') as f:
            text = f.read()
        if '/opt/python/' not in text:
            continue
        new = PY_INCLUDE_RE.sub(py_include, text)
        new = NUMPY_INCLUDE_RE.sub(np_include, new)
        if '/opt/python/' in new:
            leftovers.append(cmake_file)
        if new != text:
            # Beside it, then renamed over it: a rewrite cut short leaves the old file,
            # still with /opt/python/ in it, so the next run rewrites it again.
            tmp = f'{cmake_file}.tmp'
            with open(tmp, 'w', encoding='utf-8') as f:
                f.write(new)
            os.replace(tmp, cmake_file)
            changed += 1
    print(f'fix_rosidl_cmake: rewrote {changed} file(s) to {py_include} and {np_include}')
    for cmake_file in leftovers:
        print(f'fix_rosidl_cmake: unknown /opt/python/ path left in {cmake_file}',
              file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
