"""The application around the library: the command line (`cli`), configuration files
(`config`), the report (`report`), progress on the console (`progress`), files (`files`) and
the benchmarks (`bench`, `baselines_numpy`). It uses the library; the library never imports it.
"""
