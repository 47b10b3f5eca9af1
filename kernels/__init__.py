# The OpenCL C sources of shearwarp-cl, shipped inside the wheel as package data.
