name: slipgrip
services: {}
