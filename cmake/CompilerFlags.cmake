# Warning flags for nrslam's own targets (never exported, never -march=native).
add_library(nrslam_warnings INTERFACE)
target_compile_options(nrslam_warnings INTERFACE
  $<$<COMPILE_LANGUAGE:CXX>:-Wall -Wextra -Wno-unused-parameter>
  $<$<AND:$<COMPILE_LANGUAGE:CXX>,$<BOOL:${NRSLAM_WERROR}>>:-Werror>)
